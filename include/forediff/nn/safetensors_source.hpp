// Loading a module straight from a safetensors file: a TensorSource<T> over forediff::SafetensorsFile
// that converts every stored float dtype (F16, BF16, F32, F64) to the module's scalar type, and
// load_state_dict_file(module, path, options), the one-call form.
#pragma once

#include <string>

#include "forediff/io/safetensors.hpp"
#include "forediff/nn/state_dict.hpp"

namespace forediff {

// The source keeps its own (shared) copy of the file, so it may outlive `file`. Only floating-point
// tensors are accepted: an integer tensor under a parameter's name is almost surely the wrong file.
template <class T>
TensorSource<T> safetensors_source(const SafetensorsFile& file) {
  TensorSource<T> src;
  src.names = file.names();
  src.shape = [file](const std::string& n) { return file.shape(n); };
  src.get = [file](const std::string& n) {
    const DType d = file.dtype(n);
    FOREDIFF_CHECK(d == DType::F32 || d == DType::F64 || d == DType::F16 || d == DType::BF16,
                   "safetensors_source: '", file.source(), "' tensor '", n, "' has dtype ", dtype_name(d),
                   ", expected a float dtype (F32, F64, F16 or BF16)");
    return file.template get<T>(n);
  };
  return src;
}

// Reads `path` and loads it into `module` (see load_state_dict for strict / prefix / ignore_prefixes).
template <class T>
LoadStateDictReport load_state_dict_file(Module<T>& module, const std::string& path, const LoadOptions& opt = {}) {
  const SafetensorsFile file = SafetensorsFile::read(path);
  return load_state_dict(module, safetensors_source<T>(file), opt);
}

}  // namespace forediff

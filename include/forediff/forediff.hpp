// Umbrella header: everything forediff offers, layer by layer.
#pragma once

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/shape.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/ops/elementwise.hpp"
#include "forediff/ops/gemm.hpp"
#include "forediff/ops/indexing.hpp"
#include "forediff/ops/reduce.hpp"
#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/gradcheck.hpp"
#include "forediff/autograd/variable.hpp"

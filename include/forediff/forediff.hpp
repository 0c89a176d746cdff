// Umbrella header: everything forediff offers, layer by layer (each layer includes only those below).
#pragma once

// core: tensors, shapes, errors, threading, random numbers
#include "forediff/core/allocation_budget.hpp"
#include "forediff/core/checked_arithmetic.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/finite.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/shape.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/core/threading.hpp"
// ops: numeric kernels on plain tensors
#include "forediff/ops/conv.hpp"
#include "forediff/ops/elementwise.hpp"
#include "forediff/ops/gemm.hpp"
#include "forediff/ops/indexing.hpp"
#include "forediff/ops/linear.hpp"
#include "forediff/ops/loss.hpp"
#include "forediff/ops/norm.hpp"
#include "forediff/ops/reduce.hpp"
// autograd: Variables, differentiable ops, gradcheck
#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/gradcheck.hpp"
#include "forediff/autograd/nn_functions.hpp"
#include "forediff/autograd/variable.hpp"
// nn: modules with PyTorch's names
#include "forediff/nn/containers.hpp"
#include "forediff/nn/init.hpp"
#include "forediff/nn/layers.hpp"
#include "forediff/nn/module.hpp"
#include "forediff/nn/state_dict.hpp"
// io: safetensors, npy/npz, JSON, zarr
#include "forediff/io/checksum.hpp"
#include "forediff/io/directory_lock.hpp"
#include "forediff/io/json.hpp"
#include "forediff/io/npy.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/io/zarr.hpp"
// data: DP3 datasets
#include "forediff/data/point_cloud.hpp"
#include "forediff/data/policy_dataset.hpp"
#include "forediff/data/replay_buffer.hpp"
#include "forediff/data/sequence_sampler.hpp"
// diffusion: schedules and samplers
#include "forediff/diffusion/ddim.hpp"
#include "forediff/diffusion/ddpm.hpp"
#include "forediff/diffusion/noising.hpp"
#include "forediff/diffusion/schedule.hpp"
#include "forediff/diffusion/scheduler_config.hpp"
// models: the zoo
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/models/dp3_encoder.hpp"
#include "forediff/models/foresight.hpp"
#include "forediff/models/normalizer.hpp"
#include "forediff/models/policy_config.hpp"
#include "forediff/models/predict_checks.hpp"
#include "forediff/models/unet1d.hpp"

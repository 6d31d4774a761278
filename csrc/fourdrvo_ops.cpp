// Every op schema of the fourdrvo library, in one place; the kernels register their CPU / CUDA
// implementations in cpu/*.cpp and cuda/*.cu (cost_volume_first_layer.cpp serves both devices),
// fake kernels and all autograd live in Python (fourdrvo_ops/*.py, torch.library.register_autograd).
// Built on the LibTorch stable ABI (common/stable.h), so one build loads into every torch from the
// TORCH_TARGET_VERSION release on. The contracts are documented on the Python functions and in
// fourdrvo_ops/reference.py, which implements each op in plain PyTorch.
//
// Backward ops (leading underscore) are ops too, so torch.compile / export can trace through
// backward; the ones with a `deterministic` flag take an atomic-free path when it is set.
#include <Python.h>

#include <string>

#include "common/stable.h"

#ifndef TORCH_VERSION_BUILT
#define TORCH_VERSION_BUILT "unknown"
#endif

namespace fourdrvo {

std::string build_info() {
  std::string s = "torch=" TORCH_VERSION_BUILT;
  // The stable ABI release targeted (TORCH_TARGET_VERSION = major << 56 | minor << 48): the oldest
  // torch the library loads into.
  s += ";abi=" + std::to_string((TORCH_TARGET_VERSION >> 56) & 0xff) + "." +
       std::to_string((TORCH_TARGET_VERSION >> 48) & 0xff);
#ifdef FOURDRVO_WITH_CUDA
  s += ";cuda=1";
#ifdef FOURDRVO_CUDA_ARCHS
  s += ";archs=" FOURDRVO_CUDA_ARCHS;
#endif
#else
  s += ";cuda=0";
#endif
  return s;
}

STABLE_TORCH_LIBRARY(fourdrvo, m) {
  m.def("_build_info() -> str");

  // sampling / neighbours
  m.def("furthest_point_sample(Tensor points, int k, Tensor? lengths=None, Tensor? start_idx=None) -> Tensor");
  m.def("knn(Tensor query, Tensor ref, int k, Tensor? query_lengths=None, Tensor? ref_lengths=None)"
        " -> (Tensor, Tensor)");
  m.def("_knn_backward(Tensor grad_dist2, Tensor query, Tensor ref, Tensor idx, bool deterministic)"
        " -> (Tensor, Tensor)");

  // grouping / interpolation
  m.def("gather(Tensor features, Tensor idx) -> Tensor");
  m.def("_gather_backward(Tensor grad_out, Tensor idx, SymInt n, bool deterministic) -> Tensor");
  m.def("weighted_gather_sum(Tensor features, Tensor idx, Tensor weights) -> Tensor");
  m.def("_weighted_gather_sum_backward(Tensor grad_out, Tensor features, Tensor idx, Tensor weights,"
        " bool deterministic) -> (Tensor, Tensor)");

  // multi-scale deformable attention sampling (Deformable-DETR semantics)
  m.def("deform_sample(Tensor value, Tensor spatial_shapes, Tensor level_start_index, Tensor loc,"
        " Tensor weight) -> Tensor");
  m.def("_deform_sample_backward(Tensor grad_out, Tensor value, Tensor spatial_shapes,"
        " Tensor level_start_index, Tensor loc, Tensor weight, bool deterministic) -> (Tensor, Tensor, Tensor)");

  // attentive cost volume (PWCLO-Net / PointPWC)
  m.def("cost_volume_preact(Tensor feat1, Tensor feat2, Tensor xyz1, Tensor xyz2, Tensor idx,"
        " Tensor geo_weight, Tensor bias) -> Tensor");
  m.def("_cost_volume_preact_backward(Tensor grad_out, Tensor feat1, Tensor feat2, Tensor xyz1, Tensor xyz2,"
        " Tensor idx, Tensor geo_weight, bool deterministic)"
        " -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("cost_volume_first_layer(Tensor feat1, Tensor feat2, Tensor xyz1, Tensor xyz2, Tensor idx,"
        " Tensor weight1, Tensor weight2, Tensor geo_weight, Tensor bias) -> Tensor");
  m.def("_cost_volume_first_layer_backward(Tensor grad_out, Tensor feat1, Tensor feat2, Tensor xyz1, Tensor xyz2,"
        " Tensor idx, Tensor weight1, Tensor weight2, Tensor geo_weight, bool deterministic)"
        " -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("softmax_aggregate(Tensor scores, Tensor values, Tensor? idx=None) -> Tensor");
  m.def("_softmax_aggregate_backward(Tensor grad_out, Tensor scores, Tensor values, Tensor? idx)"
        " -> (Tensor, Tensor)");
}

// No tensor arguments, so no backend key: the catch-all CompositeExplicitAutograd serves every call.
STABLE_TORCH_LIBRARY_IMPL(fourdrvo, CompositeExplicitAutograd, m) { m.impl("_build_info", TORCH_BOX(&build_info)); }

}  // namespace fourdrvo

// A Python module with no functions: importing fourdrvo_ops._C only runs the static op
// registrations above and in the kernel files (the pybind-free pattern of pytorch/extension-cpp).
// Py_LIMITED_API (setup.py): only the limited Python C API, so one module loads into every CPython 3
// from the limited-API version on (an abi3 wheel).
PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}

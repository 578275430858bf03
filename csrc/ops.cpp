// The one schema block of the pillar_ext operator library.
//
// Every op is declared here, once; each backend registers its kernels in its own file
// (csrc/cpu/<op>.cpp, csrc/cuda/<op>.cu) with TORCH_LIBRARY_IMPL. Fake (meta) kernels and
// autograd live in Python (pillar_ext/ops/<op>.py). A backward is an op of its own.
//
// Built as the Python extension module pillar_ext._C, which has no Python API beyond two
// build facts: importing it registers the ops under torch.ops.pillar_ext.*. The CMake build
// defines PILLAR_EXT_NO_PYTHON and yields a plain shared library for
// torch.ops.load_library.

#include <torch/library.h>

#ifndef PILLAR_EXT_TORCH_VERSION
#define PILLAR_EXT_TORCH_VERSION "unknown"
#endif

#ifndef PILLAR_EXT_NO_PYTHON
#include <Python.h>

extern "C" {
PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C",
                                          "pillar_ext operator library (use torch.ops.pillar_ext)",
                                          -1, nullptr};
  PyObject* module = PyModule_Create(&module_def);
  if (module == nullptr) return nullptr;
  // Read by pillar_ext._loader to refuse a build made against another torch.
  PyModule_AddStringConstant(module, "built_with_torch", PILLAR_EXT_TORCH_VERSION);
#ifdef PILLAR_EXT_WITH_CUDA
  PyModule_AddIntConstant(module, "with_cuda", 1);
#else
  PyModule_AddIntConstant(module, "with_cuda", 0);
#endif
  return module;
}
}
#endif  // PILLAR_EXT_NO_PYTHON

TORCH_LIBRARY(pillar_ext, m) {
  // Point -> pillar pooling. out [S, C] (0 where empty), argmax [S, C] int64 (-1 where empty).
  m.def("scatter_max(Tensor src, Tensor index, SymInt num_segments) -> (Tensor, Tensor)");
  // grad_src [N, C]: grad_src[i, c] = grad_out[index[i], c] if argmax[index[i], c] == i else 0.
  m.def("scatter_max_backward(Tensor grad_out, Tensor argmax, Tensor index) -> Tensor");
  // The same out [S, C] without argmax (inference): not differentiable.
  m.def("scatter_max_values(Tensor src, Tensor index, SymInt num_segments) -> Tensor");
  // The same out [S, C] and winners [N, C] bool: row i holds its segment's maximum of
  // channel c (the row scatter_max's argmax names; all False for skipped rows). The
  // differentiable scatter_max_values: [N, C] bytes of backward state instead of [S, C] int64.
  m.def("scatter_max_winners(Tensor src, Tensor index, SymInt num_segments) -> (Tensor, Tensor)");
  // grad_src [N, C]: grad_src[i, c] = grad_out[index[i], c] if winners[i, c] else 0.
  m.def("scatter_max_winners_backward(Tensor grad_out, Tensor winners, Tensor index) -> Tensor");

  // Pillar -> point sampling; mode is "bilinear" or "nearest". out [N, C].
  m.def("bilinear_gather(Tensor grid, Tensor coords, Tensor batch_index, str mode) -> Tensor");
  // grad_grid [B, C, H, W] (grid_size), channels-last when channels_last is true.
  m.def(
      "bilinear_gather_backward(Tensor grad_out, Tensor coords, Tensor batch_index, "
      "SymInt[] grid_size, str mode, bool channels_last) -> Tensor");

  // Rotated-box overlap; iou_type is "bev" or "3d". [N, M], or [N] when aligned.
  m.def("box_iou(Tensor a, Tensor b, str iou_type, bool aligned) -> Tensor");

  // Greedy rotated NMS; labels (optional) keep classes apart; at most max_output boxes
  // (-1: no limit), so that the greedy pass can stop early. keep: int64 indices.
  m.def(
      "nms_rotated(Tensor boxes, Tensor scores, Tensor? labels, float iou_threshold, "
      "str iou_type, int max_output=-1) -> Tensor");
  // The same greedy pass with a static result shape: keep [N] int64, the kept indices first
  // and -1 after them. Nothing is read back to the host (CUDA graphs, fixed-shape decoding).
  // Rows with a negative score are padding: never kept, suppressing nothing, no IoU computed.
  m.def(
      "nms_rotated_padded(Tensor boxes, Tensor scores, Tensor? labels, float iou_threshold, "
      "str iou_type, int max_output=-1) -> Tensor");

  // Lowest index of the box strictly containing each point, -1 if none. [N] int64.
  m.def("points_in_boxes(Tensor points, Tensor boxes, bool bev_only) -> Tensor");

  // Point decoration: per point, the statistics of its pillar. out [N, 13]: p - mean (3),
  // count or log(1 + count) (1), covariance xx, yy, zz, xy, xz, yz (6), mean (3); zero rows
  // for pillar < 0. Not differentiable.
  m.def(
      "pillar_statistics(Tensor coords, Tensor pillar, SymInt num_pillars, bool log_count) -> "
      "Tensor");

  // Training-mode BatchNorm over the rows of input [N, C] (N >= 2), then ReLU, fused.
  // out [N, C] (input's dtype) = relu((input - mean) * invstd * weight + bias); mean and
  // invstd = 1 / sqrt(biased variance + eps) are [C] in the accumulation dtype (float32, or
  // float64 for float64 input), as are weight and bias.
  m.def(
      "batch_norm_relu(Tensor input, Tensor weight, Tensor bias, float eps) -> (Tensor, Tensor, "
      "Tensor)");
  // (grad_input [N, C], grad_weight [C], grad_bias [C]); the ReLU mask is recomputed from
  // input and the statistics.
  m.def(
      "batch_norm_relu_backward(Tensor grad_out, Tensor input, Tensor weight, Tensor bias, "
      "Tensor mean, Tensor invstd) -> (Tensor, Tensor, Tensor)");

  // batch_norm_relu of the columns' concatenation of inputs [N, C_i] (one dtype and N),
  // without making that concatenation: out [N, sum C_i]; weight, bias, mean, invstd
  // [sum C_i]. Each input's columns are normalised on their own, as batch norm does.
  m.def(
      "batch_norm_relu_cat(Tensor[] inputs, Tensor weight, Tensor bias, float eps) -> (Tensor, "
      "Tensor, Tensor)");
  // (grad_inputs, one [N, C_i] per input, grad_weight [sum C_i], grad_bias [sum C_i]).
  m.def(
      "batch_norm_relu_cat_backward(Tensor grad_out, Tensor[] inputs, Tensor weight, Tensor bias, "
      "Tensor mean, Tensor invstd) -> (Tensor[], Tensor, Tensor)");

  // relu(batch_norm(input) + residual): batch_norm_relu with a summand [N, C] (input's
  // dtype) added to the pre-activation before the ReLU (a residual block's second norm and
  // its shortcut), rounded once. (out, mean, invstd) as batch_norm_relu.
  m.def(
      "batch_norm_add_relu(Tensor input, Tensor residual, Tensor weight, Tensor bias, float eps) "
      "-> (Tensor, Tensor, Tensor)");
  // (grad_input [N, C], grad_residual [N, C], grad_weight [C], grad_bias [C]); the ReLU mask
  // is out > 0 (out: the forward's output, as torch's ReLU backward reads its result), and
  // grad_residual is grad_out under that mask.
  m.def(
      "batch_norm_add_relu_backward(Tensor grad_out, Tensor out, Tensor input, Tensor weight, "
      "Tensor bias, Tensor mean, Tensor invstd) -> (Tensor, Tensor, Tensor, Tensor)");
}

// GraphTrunk's packed pass (model_export/networks.py, `_PackedTrunk`) and its backward, in C++.
//
// Why C++: a reference-scenario TD3 update costs ~6 ms whatever the batch size (8 graphs or 256), and that fixed
// cost is the Python interpreter and torch's Python bindings around ~100 small ops per trunk pass, not
// arithmetic. Here the same ops are called through ATen directly, and the sparse maps (per pair means, sums onto
// targets, graph broadcasts) are one plain loop over a CSR matrix that reads and writes strided rows, so the
// concatenation of node and edge messages and the block-diagonal copies per head disappear.
//
// The arithmetic is networks.py's module docs, op for op; every tensor is [H, rows, features] with H heads (the
// actor has H = 1). float32 for training, float64 for the gradient checks (tests/test_packed.py).

#include <torch/extension.h>

#include <vector>

namespace {

// A CSR matrix [rows, cols]: row i sums weights[k] · x[indices[k]] over k in [offsets[i], offsets[i + 1]);
// `weights` empty means all ones.
struct Csr {
  const at::Tensor& offsets;
  const at::Tensor& indices;
  const at::Tensor& weights;
  int64_t cols;

  int64_t rows() const { return offsets.size(0) - 1; }
};

template <typename T>
void csr_rows(const Csr& m, const at::Tensor& x, at::Tensor& y) {
  const int64_t heads = x.size(0), width = x.size(2), rows = m.rows();
  const int64_t x_head = x.stride(0), x_row = x.stride(1), y_head = y.stride(0), y_row = y.stride(1);
  const int64_t* offsets = m.offsets.data_ptr<int64_t>();
  const int64_t* indices = m.indices.data_ptr<int64_t>();
  const T* weights = m.weights.numel() > 0 ? m.weights.data_ptr<T>() : nullptr;
  const T* xs = x.data_ptr<T>();
  T* ys = y.data_ptr<T>();
  for (int64_t h = 0; h < heads; ++h) {
    for (int64_t r = 0; r < rows; ++r) {
      T* __restrict out = ys + h * y_head + r * y_row;
      for (int64_t j = 0; j < width; ++j) out[j] = T(0);
      for (int64_t k = offsets[r]; k < offsets[r + 1]; ++k) {
        const T* __restrict in = xs + h * x_head + indices[k] * x_row;
        const T scale = weights != nullptr ? weights[k] : T(1);
        for (int64_t j = 0; j < width; ++j) out[j] += scale * in[j];
      }
    }
  }
}

// The loops index memory by these arrays, so a malformed map is refused here rather than read out of bounds
// (O(rows + nnz), small against the products).
void check_csr(const Csr& m, size_t which) {
  TORCH_CHECK(m.offsets.scalar_type() == at::kLong && m.indices.scalar_type() == at::kLong &&
                  m.offsets.is_contiguous() && m.indices.is_contiguous() && m.offsets.dim() == 1 &&
                  m.offsets.size(0) >= 1 && m.weights.is_contiguous(),
              "sparse map ", which, ": offsets and indices must be contiguous int64 vectors");
  const int64_t rows = m.rows(), nnz = m.indices.numel();
  const int64_t* offsets = m.offsets.data_ptr<int64_t>();
  const int64_t* indices = m.indices.data_ptr<int64_t>();
  TORCH_CHECK(offsets[0] == 0 && offsets[rows] == nnz, "sparse map ", which, ": offsets must run from 0 to ",
              nnz, " (its entries)");
  for (int64_t r = 0; r < rows; ++r)
    TORCH_CHECK(offsets[r] <= offsets[r + 1], "sparse map ", which, ": offsets decrease at row ", r);
  for (int64_t k = 0; k < nnz; ++k)
    TORCH_CHECK(indices[k] >= 0 && indices[k] < m.cols, "sparse map ", which, ": column ", indices[k],
                " outside [0, ", m.cols, ")");
  TORCH_CHECK(m.weights.numel() == 0 || (m.weights.dim() == 1 && m.weights.numel() == nnz), "sparse map ", which,
              ": ", m.weights.numel(), " weights for ", nnz, " entries");
}

// y = M x for every head: x [H, cols, K] (rows of unit stride, any row and head strides) into y [H, rows, K]
// (likewise; may be a column slice of a wider tensor).
void csr_into(const Csr& m, const at::Tensor& x, at::Tensor y) {
  TORCH_CHECK(x.dim() == 3 && x.size(1) == m.cols && x.stride(2) == 1, "sparse map with ", m.cols,
              " columns applied to ", x.sizes());
  TORCH_CHECK(y.dim() == 3 && y.size(0) == x.size(0) && y.size(1) == m.rows() && y.size(2) == x.size(2) &&
                  y.stride(2) == 1 && y.scalar_type() == x.scalar_type(),
              "sparse map output ", y.sizes(), " for input ", x.sizes());
  TORCH_CHECK(m.weights.numel() == 0 || m.weights.scalar_type() == x.scalar_type(), "sparse map weights of ",
              m.weights.scalar_type(), " applied to ", x.scalar_type());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "csr_into", [&] { csr_rows<scalar_t>(m, x, y); });
}

at::Tensor csr(const Csr& m, const at::Tensor& x) {
  at::Tensor y = at::empty({x.size(0), m.rows(), x.size(2)}, x.options());
  csr_into(m, x, y);
  return y;
}

// x [H, N, in] or [N, in] (shared by the heads) -> [H, N, in] (a stride-0 view for the shared case).
at::Tensor per_head(const at::Tensor& x, int64_t heads) {
  return x.dim() == 2 ? x.unsqueeze(0).expand({heads, x.size(0), x.size(1)}) : x;
}

// bias [H, out] + x [H, N, in] · weight [H, out, in]ᵀ -> [H, N, out].
at::Tensor affine(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias) {
  return at::baddbmm(bias.unsqueeze(1), per_head(x, weight.size(0)), weight.transpose(1, 2));
}

// Row p of relation r's block times W_r: means [H, P, in], weight [H, R, out, in] -> [H, P, out].
at::Tensor relation_product(const at::Tensor& means, const at::Tensor& weight, const std::vector<int64_t>& blocks) {
  at::Tensor out = at::empty({means.size(0), means.size(1), weight.size(2)}, means.options());
  for (size_t b = 0; b + 2 < blocks.size(); b += 3) {
    const int64_t relation = blocks[b], start = blocks[b + 1], length = blocks[b + 2] - start;
    at::Tensor rows = out.narrow(1, start, length);
    at::bmm_out(rows, means.narrow(1, start, length), weight.select(1, relation).transpose(1, 2));
  }
  return out;
}

// Σ over rows of grad ⊗ input: grad_rows [H, N, out], rows [H, N, in] or [N, in] -> [H, out, in].
at::Tensor weight_grad(const at::Tensor& grad_rows, const at::Tensor& rows) {
  return at::bmm(grad_rows.transpose(1, 2), per_head(rows, grad_rows.size(0)));
}

// The maps of a packed batch, in the order networks.py passes them: for source_mean, edge_mean,
// pair_to_target and graph_broadcast, the matrix then its transpose, each as (offsets, indices, weights).
struct Maps {
  std::vector<Csr> all;
  const Csr& source_mean() const { return all[0]; }
  const Csr& source_mean_t() const { return all[1]; }
  const Csr& edge_mean() const { return all[2]; }
  const Csr& edge_mean_t() const { return all[3]; }
  const Csr& pair_to_target() const { return all[4]; }
  const Csr& pair_to_target_t() const { return all[5]; }
  const Csr& graph_broadcast() const { return all[6]; }
  const Csr& graph_broadcast_t() const { return all[7]; }
};

Maps unpack_maps(const std::vector<at::Tensor>& tensors, const std::vector<int64_t>& columns) {
  TORCH_CHECK(tensors.size() == 24 && columns.size() == 8, "expected 8 sparse maps (24 tensors), got ",
              tensors.size(), " tensors and ", columns.size(), " column counts");
  Maps maps;
  for (size_t i = 0; i < 8; ++i) {
    maps.all.push_back(Csr{tensors[3 * i], tensors[3 * i + 1], tensors[3 * i + 2], columns[i]});
    check_csr(maps.all.back(), i);
  }
  return maps;
}

enum Param {
  NODE_W, NODE_B, EDGE_W, EDGE_B, OMEGA_W, OMEGA_B, CONV1_SELF, CONV1_REL, CONV1_B,
  CONV2_ROOT, CONV2_REL, CONV2_B, HEAD_W, HEAD_B, DECODER_W, DECODER_B, PARAMS
};

// Returns [out [H, V], nodes, edges, omega_code, messages1, h1, messages2, h2, z] (the forward's saved tensors).
std::vector<at::Tensor> trunk_forward(const std::vector<at::Tensor>& map_tensors, const std::vector<int64_t>& columns,
                                      const std::vector<int64_t>& blocks, const at::Tensor& node_input,
                                      const at::Tensor& edge_feat, const at::Tensor& omega_pair,
                                      const std::vector<at::Tensor>& p) {
  TORCH_CHECK(p.size() == PARAMS, "expected ", int(PARAMS), " parameters, got ", p.size());
  const Maps maps = unpack_maps(map_tensors, columns);
  const int64_t hidden = p[NODE_W].size(1), edge_hidden = p[EDGE_W].size(1);
  at::Tensor nodes = affine(node_input, p[NODE_W], p[NODE_B]).relu_();  // [H, V, hidden]
  at::Tensor edges = affine(edge_feat, p[EDGE_W], p[EDGE_B]).relu_();  // [H, E, edge_hidden]
  at::Tensor omega_code = affine(omega_pair, p[OMEGA_W], p[OMEGA_B]).relu_();  // [H, G, hidden]
  // [mean of source nodes ‖ mean of edges] per pair, both means written straight into their columns.
  at::Tensor messages1 = at::empty({nodes.size(0), maps.source_mean().rows(), hidden + edge_hidden}, nodes.options());
  csr_into(maps.source_mean(), nodes, messages1.narrow(2, 0, hidden));
  csr_into(maps.edge_mean(), edges, messages1.narrow(2, hidden, edge_hidden));
  // h = ReLU(Σ_r W_r mean_r + W_self x + b): the sum onto targets first, then the self term added in place.
  at::Tensor h1 = csr(maps.pair_to_target(), relation_product(messages1, p[CONV1_REL], blocks));
  h1.baddbmm_(nodes, p[CONV1_SELF].transpose(1, 2)).add_(p[CONV1_B].unsqueeze(1)).relu_();
  at::Tensor messages2 = csr(maps.source_mean(), h1);
  at::Tensor h2 = csr(maps.pair_to_target(), relation_product(messages2, p[CONV2_REL], blocks));
  h2.baddbmm_(h1, p[CONV2_ROOT].transpose(1, 2)).add_(p[CONV2_B].unsqueeze(1)).relu_();
  // The ω half of the FF layer once per graph, broadcast to its nodes.
  at::Tensor head_w = p[HEAD_W];
  at::Tensor omega_part =
      at::baddbmm(p[HEAD_B].unsqueeze(1), omega_code, head_w.narrow(2, hidden, hidden).transpose(1, 2));
  at::Tensor z = csr(maps.graph_broadcast(), omega_part);
  z.baddbmm_(h2, head_w.narrow(2, 0, hidden).transpose(1, 2)).relu_();
  at::Tensor out = at::baddbmm(p[DECODER_B].unsqueeze(1), z, p[DECODER_W].transpose(1, 2)).squeeze(-1);
  return {out, nodes, edges, omega_code, messages1, h1, messages2, h2, z};
}

// The gradients of trunk_forward's output: [grad_input (undefined unless need_input), then the 16 parameters'
// gradients (undefined unless need_weights)]. `saved` is trunk_forward's result without `out`.
std::vector<at::Tensor> trunk_backward(const at::Tensor& grad, const std::vector<at::Tensor>& map_tensors,
                                       const std::vector<int64_t>& columns, const std::vector<int64_t>& blocks,
                                       const at::Tensor& node_input, const at::Tensor& edge_feat,
                                       const at::Tensor& omega_pair, const std::vector<at::Tensor>& p,
                                       const std::vector<at::Tensor>& saved, bool need_input, bool need_weights) {
  TORCH_CHECK(p.size() == PARAMS && saved.size() == 8, "trunk_backward: expected ", int(PARAMS),
              " parameters and 8 saved tensors");
  const Maps maps = unpack_maps(map_tensors, columns);
  const at::Tensor &nodes = saved[0], &edges = saved[1], &omega_code = saved[2], &messages1 = saved[3],
                   &h1 = saved[4], &messages2 = saved[5], &h2 = saved[6], &z = saved[7];
  const int64_t heads = p[NODE_W].size(0), hidden = p[NODE_W].size(1), edge_hidden = p[EDGE_W].size(1);
  const at::Tensor head_w = p[HEAD_W];
  at::Tensor grad_out = grad.reshape({heads, -1, 1});  // [H, V, 1]
  at::Tensor grad_z = at::threshold_backward(grad_out * p[DECODER_W], z, 0);  // [H, V, hidden]
  at::Tensor grad_h2 = at::threshold_backward(at::bmm(grad_z, head_w.narrow(2, 0, hidden)), h2, 0);
  at::Tensor grad_pairs2 = csr(maps.pair_to_target_t(), grad_h2);

  // The relation products' input gradients (and weight gradients, 0 for relations without pairs).
  auto relation_backward = [&](const at::Tensor& grad_pairs, const at::Tensor& means, const at::Tensor& weight,
                               at::Tensor& grad_weight) {
    at::Tensor grad_means = at::empty_like(means);
    if (need_weights) grad_weight = at::zeros_like(weight);
    for (size_t b = 0; b + 2 < blocks.size(); b += 3) {
      const int64_t relation = blocks[b], start = blocks[b + 1], length = blocks[b + 2] - start;
      at::Tensor g = grad_pairs.narrow(1, start, length);
      at::Tensor rows = grad_means.narrow(1, start, length);
      at::bmm_out(rows, g, weight.select(1, relation));
      if (need_weights) {
        at::Tensor w = grad_weight.select(1, relation);
        at::bmm_out(w, g.transpose(1, 2), means.narrow(1, start, length));
      }
    }
    return grad_means;
  };

  at::Tensor grad_conv2_rel, grad_conv1_rel;
  at::Tensor grad_messages2 = relation_backward(grad_pairs2, messages2, p[CONV2_REL], grad_conv2_rel);
  at::Tensor grad_h1 = csr(maps.source_mean_t(), grad_messages2);
  grad_h1 = at::threshold_backward(grad_h1.baddbmm_(grad_h2, p[CONV2_ROOT]), h1, 0);
  at::Tensor grad_pairs1 = csr(maps.pair_to_target_t(), grad_h1);
  at::Tensor grad_messages1 = relation_backward(grad_pairs1, messages1, p[CONV1_REL], grad_conv1_rel);
  at::Tensor grad_nodes = csr(maps.source_mean_t(), grad_messages1.narrow(2, 0, hidden));
  grad_nodes = at::threshold_backward(grad_nodes.baddbmm_(grad_h1, p[CONV1_SELF]), nodes, 0);

  std::vector<at::Tensor> grads(1 + PARAMS);
  if (need_input) {
    at::Tensor grad_input = at::bmm(grad_nodes, p[NODE_W]);  // [H, V, in]
    grads[0] = node_input.dim() == 2 ? grad_input.sum(0) : grad_input;  // one input shared by the heads
  }
  if (need_weights) {
    at::Tensor grad_omega_part = csr(maps.graph_broadcast_t(), grad_z);  // [H, G, hidden]
    at::Tensor grad_omega =
        at::threshold_backward(at::bmm(grad_omega_part, head_w.narrow(2, hidden, hidden)), omega_code, 0);
    at::Tensor grad_edges =
        at::threshold_backward(csr(maps.edge_mean_t(), grad_messages1.narrow(2, hidden, edge_hidden)), edges, 0);
    grads[1 + NODE_W] = weight_grad(grad_nodes, node_input);
    grads[1 + NODE_B] = grad_nodes.sum(1);
    grads[1 + EDGE_W] = weight_grad(grad_edges, edge_feat);
    grads[1 + EDGE_B] = grad_edges.sum(1);
    grads[1 + OMEGA_W] = weight_grad(grad_omega, omega_pair);
    grads[1 + OMEGA_B] = grad_omega.sum(1);
    grads[1 + CONV1_SELF] = weight_grad(grad_h1, nodes);
    grads[1 + CONV1_REL] = grad_conv1_rel;
    grads[1 + CONV1_B] = grad_h1.sum(1);
    grads[1 + CONV2_ROOT] = weight_grad(grad_h2, h1);
    grads[1 + CONV2_REL] = grad_conv2_rel;
    grads[1 + CONV2_B] = grad_h2.sum(1);
    grads[1 + HEAD_W] = at::cat({weight_grad(grad_z, h2), weight_grad(grad_omega_part, omega_code)}, -1);
    grads[1 + HEAD_B] = grad_omega_part.sum(1);
    grads[1 + DECODER_W] = weight_grad(grad_out, z);
    grads[1 + DECODER_B] = grad_out.sum(1);
  }
  return grads;
}

// y = M x (tests: the loop against a dense product).
at::Tensor csr_product(const at::Tensor& offsets, const at::Tensor& indices, const at::Tensor& weights,
                       int64_t cols, const at::Tensor& x) {
  const Csr m{offsets, indices, weights, cols};
  check_csr(m, 0);
  return csr(m, x);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "GraphTrunk's packed pass and its backward (model_export.networks._PackedTrunk)";
  m.def("trunk_forward", &trunk_forward);
  m.def("trunk_backward", &trunk_backward);
  m.def("csr_product", &csr_product);
}

// Fused CPU kernel of lags.ops.gaussian_splat (paper eqs. (1)-(2)); see gaussian_splat.py.
//
// Why it exists: the pure-PyTorch path materialises every (Gaussian, voxel) pair of a chunk and runs
// the C-wide work as CSR sparse products, so on CPU it is bound by memory passes over pair tensors
// and by the per-chunk sort. Here each pair is visited once, in registers: the footprint box's
// (x, y) columns are walked and, along each column, either every voxel of the box (box_scan: the
// release's cube without a cutoff, where cutoff_sq is inf) or the z-interval inside the cutoff
// ellipsoid, solved in closed form and clipped to the box (the same formulas as enumerate_pairs in
// gaussian_splat.py, so both paths select the same pairs); the pair's contributions go straight into
// the voxel accumulators. Nothing per pair is stored.
//
// Threads own disjoint slabs of grid rows (b * X + x), so no two threads write the same voxel; the
// per-Gaussian sums of the backward are kept per slab and added up at the end.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// Partial sums of the backward's per-pair dot product (a multiple of every SIMD width in use).
constexpr int kLanes = 32;

struct Grid {
  int64_t nx, ny, nz;
  double gmin[3], vs[3];
  double cutoff_sq, pad;  // cutoff_sq = inf: no cutoff, every voxel of the box counts
  bool box_scan;  // test every voxel of the footprint box instead of solving each column's interval
};

// Walks the pairs of Gaussian `gi` whose grid row (b * X + x) lies in [row_begin, row_end) and calls
// visit(voxel, offset_x, offset_y, offset_z, q) for each with q <= cutoff^2.
template <typename scalar_t, typename Visit>
inline void for_each_pair(const Grid& grid, const scalar_t* mu, const scalar_t* prec, int64_t batch,
                          const int64_t* lo, const int64_t* size, int64_t row_begin, int64_t row_end,
                          Visit&& visit) {
  const int64_t x_begin = std::max(lo[0], row_begin - batch * grid.nx);
  const int64_t x_end = std::min(lo[0] + size[0], row_end - batch * grid.nx);
  if (x_begin >= x_end || size[1] <= 0) return;
  const scalar_t c2 = static_cast<scalar_t>(grid.cutoff_sq);
  const scalar_t gmin0 = grid.gmin[0], gmin1 = grid.gmin[1], gmin2 = grid.gmin[2];
  const scalar_t vs0 = grid.vs[0], vs1 = grid.vs[1], vs2 = grid.vs[2];
  const scalar_t pad = grid.pad;
  // precision row-major 3x3: xx xy xz / yx yy yz / zx zy zz
  const scalar_t p_xx = prec[0], p_xy = prec[1], p_xz = prec[2], p_yy = prec[4], p_yz = prec[5],
                 p_zz = prec[8];
  for (int64_t x = x_begin; x < x_end; ++x) {
    const scalar_t dx = gmin0 + (static_cast<scalar_t>(x) + scalar_t(0.5)) * vs0 - mu[0];
    for (int64_t y = lo[1]; y < lo[1] + size[1]; ++y) {
      const scalar_t dy = gmin1 + (static_cast<scalar_t>(y) + scalar_t(0.5)) * vs1 - mu[1];
      // q(dz) = p_zz dz^2 + 2 lin dz + cst along the column.
      const scalar_t lin = p_xz * dx + p_yz * dy;
      const scalar_t cst = p_xx * dx * dx + 2 * p_xy * dx * dy + p_yy * dy * dy;
      const int64_t column = ((batch * grid.nx + x) * grid.ny + y) * grid.nz;
      if (grid.box_scan) {  // every voxel of the box, one Mahalanobis test each (q <= inf: all)
        for (int64_t z = lo[2]; z < lo[2] + size[2]; ++z) {
          const scalar_t dz = gmin2 + (static_cast<scalar_t>(z) + scalar_t(0.5)) * vs2 - mu[2];
          const scalar_t q = (p_zz * dz + 2 * lin) * dz + cst;
          if (q <= c2) visit(column + z, dx, dy, dz, q);
        }
        continue;
      }
      const scalar_t disc = lin * lin - p_zz * (cst - c2);
      if (!(disc >= 0)) continue;
      const scalar_t root = std::sqrt(disc);
      const scalar_t z_lo = mu[2] + (-lin - root) / p_zz;
      const scalar_t z_hi = mu[2] + (-lin + root) / p_zz;
      scalar_t first = std::ceil((z_lo - gmin2) / vs2 - scalar_t(0.5) - pad);
      scalar_t last = std::floor((z_hi - gmin2) / vs2 - scalar_t(0.5) + pad);
      // clipped to the box's z-range (the box may be the cube, smaller than the ellipsoid's box)
      first = std::min(std::max(first, static_cast<scalar_t>(lo[2])), static_cast<scalar_t>(grid.nz));
      last = std::min(last, static_cast<scalar_t>(lo[2] + size[2] - 1));
      if (!(last >= first)) continue;
      const int64_t z0 = static_cast<int64_t>(first), z1 = static_cast<int64_t>(last);
      const scalar_t dz_first = gmin2 + (first + scalar_t(0.5)) * vs2 - mu[2];
      for (int64_t z = z0; z <= z1; ++z) {
        const scalar_t dz = dz_first + static_cast<scalar_t>(z - z0) * vs2;
        const scalar_t q = (p_zz * dz + 2 * lin) * dz + cst;
        if (q <= c2) visit(column + z, dx, dy, dz, q);
      }
    }
  }
}

Grid make_grid(const std::vector<int64_t>& grid_shape, const std::vector<double>& grid_min,
               const std::vector<double>& voxel_size, double cutoff_sq, double pad, bool box_scan) {
  TORCH_CHECK(grid_shape.size() == 3 && grid_min.size() == 3 && voxel_size.size() == 3,
              "gaussian_splat_cpu: grid_shape, grid_min and voxel_size must have 3 entries");
  Grid grid{grid_shape[0], grid_shape[1], grid_shape[2], {}, {}, cutoff_sq, pad, box_scan};
  for (int a = 0; a < 3; ++a) {
    grid.gmin[a] = grid_min[a];
    grid.vs[a] = voxel_size[a];
  }
  return grid;
}

void check_inputs(const torch::Tensor& means, const torch::Tensor& precision,
                  const torch::Tensor& weight_scale, const torch::Tensor& features,
                  const torch::Tensor& order, const torch::Tensor& lo, const torch::Tensor& size) {
  const auto n = means.size(0);
  for (const auto* t : {&means, &precision, &weight_scale, &features}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() && t->scalar_type() == means.scalar_type(),
                "gaussian_splat_cpu: float inputs must be contiguous CPU tensors of one dtype");
  }
  TORCH_CHECK(means.dim() == 2 && means.size(1) == 3, "gaussian_splat_cpu: means must be (N, 3)");
  TORCH_CHECK(precision.dim() == 3 && precision.size(0) == n && precision.size(1) == 3 &&
                  precision.size(2) == 3,
              "gaussian_splat_cpu: precision must be (N, 3, 3)");
  TORCH_CHECK(weight_scale.dim() == 1 && weight_scale.size(0) == n,
              "gaussian_splat_cpu: weight_scale must be (N,)");
  TORCH_CHECK(features.dim() == 2 && features.size(0) == n, "gaussian_splat_cpu: features must be (N, C)");
  const auto m = order.size(0);
  for (const auto* t : {&order, &lo, &size}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() && t->scalar_type() == torch::kInt64 &&
                    t->size(0) == m,
                "gaussian_splat_cpu: order, lo and size must be contiguous int64 CPU tensors of M rows");
  }
}

// The Gaussians of one call, as raw pointers: inputs indexed by the flat Gaussian index gi, the plan's
// footprint boxes by the position j in the plan's order.
template <typename scalar_t>
struct Gaussians {
  int64_t count, planned, channels;  // N inputs, M planned (non-empty boxes), C
  const int64_t *order, *lo, *size, *batch;
  const scalar_t *means, *precision, *weight_scale, *features;

  Gaussians(const torch::Tensor& means_t, const torch::Tensor& precision_t,
            const torch::Tensor& weight_scale_t, const torch::Tensor& features_t,
            const torch::Tensor& order_t, const torch::Tensor& lo_t, const torch::Tensor& size_t,
            const torch::Tensor& batch_t)
      : count(means_t.size(0)), planned(order_t.size(0)), channels(features_t.size(1)),
        order(order_t.data_ptr<int64_t>()), lo(lo_t.data_ptr<int64_t>()),
        size(size_t.data_ptr<int64_t>()), batch(batch_t.data_ptr<int64_t>()),
        means(means_t.data_ptr<scalar_t>()), precision(precision_t.data_ptr<scalar_t>()),
        weight_scale(weight_scale_t.data_ptr<scalar_t>()), features(features_t.data_ptr<scalar_t>()) {}

  // The pairs of the j-th planned Gaussian within grid rows [row_begin, row_end), see for_each_pair.
  template <typename Visit>
  void pairs(const Grid& grid, int64_t j, int64_t row_begin, int64_t row_end, Visit&& visit) const {
    const int64_t gi = order[j];
    for_each_pair<scalar_t>(grid, means + 3 * gi, precision + 9 * gi, batch[j], lo + 3 * j, size + 3 * j,
                            row_begin, row_end, visit);
  }
};

// Forward sums per voxel: log_free (sum log(1 - g) over g < 1), zero_factors (count of g == 1),
// denom (sum w), density (sum g), numer (V, C) (sum w e). All outputs are zero-initialised by the
// caller.
template <typename scalar_t>
void forward_impl(const Grid& grid, int64_t batch_size, const Gaussians<scalar_t>& gs,
                  torch::Tensor& log_free, torch::Tensor& zero_factors, torch::Tensor& denom,
                  torch::Tensor& density, torch::Tensor& numer) {
  const int64_t channels = gs.channels;
  scalar_t* log_free_p = log_free.data_ptr<scalar_t>();
  scalar_t* zeros_p = zero_factors.data_ptr<scalar_t>();
  scalar_t* denom_p = denom.data_ptr<scalar_t>();
  scalar_t* density_p = density.data_ptr<scalar_t>();
  scalar_t* numer_p = numer.data_ptr<scalar_t>();
  at::parallel_for(0, batch_size * grid.nx, 1, [&](int64_t row_begin, int64_t row_end) {
    for (int64_t j = 0; j < gs.planned; ++j) {
      const int64_t gi = gs.order[j];
      const scalar_t k = gs.weight_scale[gi];
      const scalar_t* e = gs.features + gi * channels;
      gs.pairs(grid, j, row_begin, row_end, [&](int64_t v, scalar_t, scalar_t, scalar_t, scalar_t q) {
        const scalar_t g = std::exp(scalar_t(-0.5) * q);
        // A pair whose g underflows to 0 adds exactly nothing (log1p(-0) = 0, w = 0, w e = 0 for
        // finite e): skip its C-wide work. The release's cube has many (its far tails along the
        // short axes of elongated Gaussians, q > ~208 in float32).
        if (g == 0) return;
        if (g >= 1) {
          zeros_p[v] += 1;
        } else {
          log_free_p[v] += std::log1p(-g);
        }
        const scalar_t w = k * g;
        denom_p[v] += w;
        density_p[v] += g;
        scalar_t* out = numer_p + v * channels;
#pragma omp simd
        for (int64_t c = 0; c < channels; ++c) out[c] += w * e[c];
      });
    }
  });
}

// Backward: per-slab partial sums per Gaussian of dL/de (S, N, C), dL/dweight_scale (S, N) and the
// moments (S, N, 12) = sum over pairs of dL/dq * [d, d d^T] with d = x - mu.
template <typename scalar_t>
void backward_impl(const Grid& grid, int64_t batch_size, const Gaussians<scalar_t>& gs,
                   const torch::Tensor& grad_feat,
                   const torch::Tensor& ratio, const torch::Tensor& grad_denom,
                   const torch::Tensor& grad_occ_total, const torch::Tensor& zero_factors,
                   const torch::Tensor& free_all,
                   torch::Tensor& grad_features, torch::Tensor& grad_scale, torch::Tensor& moments) {
  const int64_t n = gs.count, channels = gs.channels;
  const scalar_t* grad_feat_p = grad_feat.data_ptr<scalar_t>();
  const scalar_t* ratio_p = ratio.data_ptr<scalar_t>();
  const scalar_t* grad_denom_p = grad_denom.data_ptr<scalar_t>();
  const scalar_t* grad_occ_p = grad_occ_total.data_ptr<scalar_t>();
  const scalar_t* zeros_p = zero_factors.data_ptr<scalar_t>();
  const scalar_t* free_p = free_all.data_ptr<scalar_t>();
  // One partial buffer per slab of rows (not per thread id): correct whatever the threading runtime.
  const int64_t slabs = grad_features.size(0), rows = batch_size * grid.nx;
  at::parallel_for(0, slabs, 1, [&](int64_t slab_begin, int64_t slab_end) {
    for (int64_t slab = slab_begin; slab < slab_end; ++slab) {
      const int64_t row_begin = rows * slab / slabs, row_end = rows * (slab + 1) / slabs;
      scalar_t* ge_base = grad_features.data_ptr<scalar_t>() + slab * n * channels;
      scalar_t* scale_base = grad_scale.data_ptr<scalar_t>() + slab * n;
      scalar_t* mom_base = moments.data_ptr<scalar_t>() + slab * n * 12;
      for (int64_t j = 0; j < gs.planned; ++j) {
        const int64_t gi = gs.order[j];
        const scalar_t k = gs.weight_scale[gi];
        const scalar_t* e = gs.features + gi * channels;
        scalar_t* ge = ge_base + gi * channels;
        scalar_t scale_sum = 0;
        scalar_t mom[12] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
        auto visit = [&](int64_t v, scalar_t dx, scalar_t dy, scalar_t dz, scalar_t q) {
          const scalar_t g = std::exp(scalar_t(-0.5) * q);
          if (g == 0) return;  // every term below is a multiple of g (exactly 0), see forward_impl
          const scalar_t w = k * g;
          const scalar_t r = ratio_p[v];
          const scalar_t* gf = grad_feat_p + v * channels;
          // dL/dnumer_v = r * dL/dfeat_v: dL/de_i += w dL/dnumer_v, <dL/dnumer_v, e_i> in one pass.
          const scalar_t wr = w * r;
          // The dot product runs on kLanes independent partial sums: one accumulator would chain
          // every add on the previous one (latency-bound, ~3x slower at C = 256).
          scalar_t lanes[kLanes] = {};
          int64_t c = 0;
          for (; c + kLanes <= channels; c += kLanes) {
#pragma omp simd
            for (int l = 0; l < kLanes; ++l) {
              ge[c + l] += wr * gf[c + l];
              lanes[l] += e[c + l] * gf[c + l];
            }
          }
          scalar_t dot = 0;
          for (; c < channels; ++c) {
            ge[c] += wr * gf[c];
            dot += e[c] * gf[c];
          }
          for (int l = 0; l < kLanes; ++l) dot += lanes[l];
          const scalar_t grad_w = r * dot + grad_denom_p[v];
          scale_sum += grad_w * g;
          // d occ / d g_i = prod_{j != i} (1 - g_j), exact zero factors counted apart. For g < 1 it is
          // prod_j (1 - g_j) / (1 - g_i): 1 - g is exact for g >= 1/2 (Sterbenz), so the division
          // is as accurate as exp(log_free - log1p(-g)) and avoids two transcendentals per pair.
          const scalar_t zeros_here = zeros_p[v];
          scalar_t others;
          if (g >= 1) {
            others = zeros_here == 1 ? free_p[v] : scalar_t(0);
          } else {
            others = zeros_here == 0 ? free_p[v] / (scalar_t(1) - g) : scalar_t(0);
          }
          const scalar_t grad_g = grad_occ_p[v] * others + grad_w * k;
          const scalar_t grad_q = scalar_t(-0.5) * g * grad_g;
          const scalar_t d[3] = {dx, dy, dz};
          for (int a = 0; a < 3; ++a) {
            mom[a] += grad_q * d[a];
            for (int b = 0; b < 3; ++b) mom[3 + 3 * a + b] += grad_q * d[a] * d[b];
          }
        };
        gs.pairs(grid, j, row_begin, row_end, visit);
        scale_base[gi] += scale_sum;
        for (int a = 0; a < 12; ++a) mom_base[gi * 12 + a] += mom[a];
      }
    }
  });
}

std::vector<torch::Tensor> splat_forward(torch::Tensor means, torch::Tensor precision,
                                         torch::Tensor weight_scale, torch::Tensor features,
                                         torch::Tensor order, torch::Tensor lo, torch::Tensor size,
                                         torch::Tensor batch, int64_t batch_size,
                                         std::vector<int64_t> grid_shape, std::vector<double> grid_min,
                                         std::vector<double> voxel_size, double cutoff_sq, double pad,
                                         bool box_scan) {
  check_inputs(means, precision, weight_scale, features, order, lo, size);
  const Grid grid = make_grid(grid_shape, grid_min, voxel_size, cutoff_sq, pad, box_scan);
  const int64_t voxels = batch_size * grid.nx * grid.ny * grid.nz;
  auto log_free = torch::zeros({voxels}, means.options());
  auto zero_factors = torch::zeros({voxels}, means.options());
  auto denom = torch::zeros({voxels}, means.options());
  auto density = torch::zeros({voxels}, means.options());
  auto numer = torch::zeros({voxels, features.size(1)}, means.options());
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gaussian_splat_cpu_forward", [&] {
    const Gaussians<scalar_t> gs(means, precision, weight_scale, features, order, lo, size, batch);
    forward_impl<scalar_t>(grid, batch_size, gs, log_free, zero_factors, denom, density, numer);
  });
  return {log_free, zero_factors, denom, density, numer};
}

std::vector<torch::Tensor> splat_backward(
    torch::Tensor means, torch::Tensor precision, torch::Tensor weight_scale, torch::Tensor features,
    torch::Tensor order, torch::Tensor lo, torch::Tensor size, torch::Tensor batch, int64_t batch_size,
    std::vector<int64_t> grid_shape, std::vector<double> grid_min, std::vector<double> voxel_size,
    double cutoff_sq, double pad, bool box_scan, torch::Tensor grad_feat, torch::Tensor ratio,
    torch::Tensor grad_denom,
    torch::Tensor grad_occ_total, torch::Tensor zero_factors, torch::Tensor free_all) {
  check_inputs(means, precision, weight_scale, features, order, lo, size);
  const Grid grid = make_grid(grid_shape, grid_min, voxel_size, cutoff_sq, pad, box_scan);
  const int64_t voxels = batch_size * grid.nx * grid.ny * grid.nz;
  TORCH_CHECK(grad_feat.is_contiguous() && grad_feat.size(0) == voxels &&
                  grad_feat.size(1) == features.size(1),
              "gaussian_splat_cpu: grad_feat must be a contiguous (V, C) tensor");
  for (const auto* t : {&ratio, &grad_denom, &grad_occ_total, &zero_factors, &free_all}) {
    TORCH_CHECK(t->is_contiguous() && t->numel() == voxels && t->scalar_type() == means.scalar_type(),
                "gaussian_splat_cpu: per-voxel tensors must be contiguous (V,) of the input dtype");
  }
  const int64_t slabs = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), batch_size * grid.nx));
  const int64_t n = means.size(0);
  auto grad_features = torch::zeros({slabs, n, features.size(1)}, means.options());
  auto grad_scale = torch::zeros({slabs, n}, means.options());
  auto moments = torch::zeros({slabs, n, 12}, means.options());
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "gaussian_splat_cpu_backward", [&] {
    const Gaussians<scalar_t> gs(means, precision, weight_scale, features, order, lo, size, batch);
    backward_impl<scalar_t>(grid, batch_size, gs, grad_feat, ratio, grad_denom, grad_occ_total,
                            zero_factors, free_all, grad_features, grad_scale, moments);
  });
  return {grad_features.sum(0), grad_scale.sum(0), moments.sum(0)};
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &splat_forward, "Fused CPU splat: per-voxel sums (log_free, zero_factors, denom, density, numer)");
  m.def("backward", &splat_backward, "Fused CPU splat backward: per-Gaussian gradient sums");
}

// Fused multi-head softmax attention for XLA:CPU, registered with jax.ffi (vitjax/kernels/attention_ffi.py builds and
// loads it). Flash-style forward: per (batch, head) the keys are transposed once, then each block of query rows
// runs over the keys in blocks with an online softmax, so nothing N x N is ever in memory.
//
//   inputs  q (..., N, D) already scaled by 1/sqrt(D), k (..., N, D), v (..., N, D): float32, or bfloat16
//           (VitjaxAttentionBF16: widened to float32 once per head, every product and sum in float32), leading
//           axes (batch, heads, and any vmap adds) flattened into one
//   outputs out (..., N, D) float32, lse (..., N) float32 (each row's log-sum-exp, for the JAX backward)
//
// Vectorised with GCC vector extensions (8 floats; -march=native picks AVX2/FMA or AVX-512 encodings), D a
// multiple of 16. Work is (batch x head x query block) items shared through an atomic counter by the calling
// thread and tasks on XLA's intra-op thread pool: the caller never waits on a task that has not started, so a
// busy pool only means the caller does more of the work itself.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));  // unaligned loads and stores
typedef int32_t v8i __attribute__((vector_size(32)));

constexpr int kRows = 6;        // query rows per micro-tile: 12 accumulators of the score tile, 2 vectors wide
constexpr int kKeyBlock = 128;  // keys per online-softmax step
constexpr int kQueryBlock = 48; // query rows per work item (8 micro-tiles)
constexpr int kMaxHeadDim = 128;  // ViT-S: 64

inline v8 load(const float* p) { return *reinterpret_cast<const v8u*>(p); }
inline void store(float* p, v8 x) { *reinterpret_cast<v8u*>(p) = x; }
inline v8 splat(float x) { return v8{x, x, x, x, x, x, x, x}; }

// exp(x) for x <= 0 (scores minus their row maximum): 2^n * p(r), r = x - n ln2 in [-ln2/2, ln2/2], p of degree 6
// (relative error about 2e-7); below -87 it is 0 as far as float32 is concerned.
inline v8 exp_neg(v8 x) {
  x = x < splat(-87.0f) ? splat(-87.0f) : x;
  v8 t = x * splat(1.44269504088896341f) - splat(0.5f);
  v8i n = __builtin_convertvector(t, v8i);  // truncation toward 0 of a negative number: ceil, i.e. round(x log2 e)
  v8 nf = __builtin_convertvector(n, v8);
  v8 r = x - nf * splat(0.693145751953125f) - nf * splat(1.428606765330187e-06f);
  v8 p = splat(1.3888949e-3f);
  p = p * r + splat(8.3333414e-3f);
  p = p * r + splat(4.1666665e-2f);
  p = p * r + splat(1.6666666e-1f);
  p = p * r + splat(0.5f);
  p = p * r + splat(1.0f);
  p = p * r + splat(1.0f);
  v8i bits = (n + 127) << 23;
  v8 scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return p * scale;
}

// bfloat16 is the top half of a float32: widening is exact.
inline float widen(uint16_t h) {
  const uint32_t bits = static_cast<uint32_t>(h) << 16;
  float f;
  std::memcpy(&f, &bits, sizeof f);
  return f;
}

inline float hmax(v8 x) {
  float m = x[0];
  for (int i = 1; i < 8; ++i) m = std::max(m, x[i]);
  return m;
}

inline float hsum(v8 x) {
  float s = 0.0f;
  for (int i = 0; i < 8; ++i) s += x[i];
  return s;
}

// scores[r][j] = sum_d q[r][d] * kt[d][j] for R rows and `nk` keys (a multiple of 16) of a key block.
template <int R>
void score_tile(const float* q, int64_t d_model, const float* kt, int64_t n_keys, int nk, float* scores) {
  for (int j = 0; j < nk; j += 16) {
    v8 acc[R][2];
    for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = splat(0.0f);
    for (int64_t d = 0; d < d_model; ++d) {
      const float* kd = kt + d * n_keys + j;
      v8 k0 = load(kd), k1 = load(kd + 8);
      for (int r = 0; r < R; ++r) {
        v8 qr = splat(q[r * d_model + d]);
        acc[r][0] += qr * k0;
        acc[r][1] += qr * k1;
      }
    }
    for (int r = 0; r < R; ++r) {
      store(scores + r * kKeyBlock + j, acc[r][0]);
      store(scores + r * kKeyBlock + j + 8, acc[r][1]);
    }
  }
}

// acc[r][:] += sum_j p[r][j] * v[j][:] for R rows, nk keys of the block, D columns (a multiple of 16).
template <int R>
void value_tile(const float* p, const float* v, int64_t d_model, int nk, float* acc) {
  for (int64_t c = 0; c < d_model; c += 16) {
    v8 a[R][2];
    for (int r = 0; r < R; ++r) {
      a[r][0] = load(acc + r * d_model + c);
      a[r][1] = load(acc + r * d_model + c + 8);
    }
    for (int j = 0; j < nk; ++j) {
      const float* vj = v + j * d_model + c;
      v8 v0 = load(vj), v1 = load(vj + 8);
      for (int r = 0; r < R; ++r) {
        v8 pr = splat(p[r * kKeyBlock + j]);
        a[r][0] += pr * v0;
        a[r][1] += pr * v1;
      }
    }
    for (int r = 0; r < R; ++r) {
      store(acc + r * d_model + c, a[r][0]);
      store(acc + r * d_model + c + 8, a[r][1]);
    }
  }
}

// Online-softmax state of a work item's query rows: running max, running sum, unnormalised output.
struct RowState {
  float m[kQueryBlock], l[kQueryBlock];
  alignas(32) float acc[kQueryBlock * kMaxHeadDim];
};

// One key block for R query rows (from row `r0` of the item): scores, softmax update, value accumulation.
template <int R>
void attend_block(const float* q, const float* kt, int64_t n_pad, const float* v, int64_t d_model, int nk,
                  RowState& st, int r0) {
  alignas(32) float scores[R * kKeyBlock];
  const int nk16 = (nk + 15) / 16 * 16;  // kt is zero-padded to 16 keys; the padded scores are masked below
  score_tile<R>(q, d_model, kt, n_pad, nk16, scores);
  for (int r = 0; r < R; ++r) {
    float* s = scores + r * kKeyBlock;
    for (int j = nk; j < nk16; ++j) s[j] = -INFINITY;
    v8 mx = splat(-INFINITY);
    for (int j = 0; j < nk16; j += 8) mx = mx > load(s + j) ? mx : load(s + j);
    float& m = st.m[r0 + r];
    const float m_new = std::max(m, hmax(mx));
    const float rescale = m == -INFINITY ? 0.0f : std::exp(m - m_new);
    v8 sum = splat(0.0f);
    for (int j = 0; j < nk16; j += 8) {
      v8 e = exp_neg(load(s + j) - splat(m_new));
      store(s + j, e);
      sum += e;
    }
    st.l[r0 + r] = st.l[r0 + r] * rescale + hsum(sum);
    m = m_new;
    if (rescale != 1.0f) {
      float* a = st.acc + (r0 + r) * d_model;
      for (int64_t c = 0; c < d_model; c += 8) store(a + c, load(a + c) * splat(rescale));
    }
  }
  value_tile<R>(scores, v, d_model, nk, st.acc + r0 * d_model);
}

using BlockFn = void (*)(const float*, const float*, int64_t, const float*, int64_t, int, RowState&, int);
constexpr BlockFn kBlockFns[kRows + 1] = {nullptr, attend_block<1>, attend_block<2>, attend_block<3>,
                                          attend_block<4>, attend_block<5>, attend_block<6>};

// `rows` (<= kQueryBlock) query rows against all keys, key block by key block: each block of K^T and V (2 x 32 KB
// at head_dim 64) is read from cache by every micro-tile of the item, not streamed from memory once per tile.
void attend_rows(const float* q, const float* kt, int64_t n_pad, const float* v, int64_t n, int64_t d_model,
                 int rows, float* out, float* lse) {
  RowState st;
  for (int r = 0; r < rows; ++r) st.m[r] = -INFINITY, st.l[r] = 0.0f;
  std::fill(st.acc, st.acc + rows * d_model, 0.0f);
  for (int64_t k0 = 0; k0 < n; k0 += kKeyBlock) {
    const int nk = static_cast<int>(std::min<int64_t>(kKeyBlock, n - k0));
    for (int r0 = 0; r0 < rows; r0 += kRows) {
      const int tile = std::min(kRows, rows - r0);
      kBlockFns[tile](q + r0 * d_model, kt + k0, n_pad, v + k0 * d_model, d_model, nk, st, r0);
    }
  }
  for (int r = 0; r < rows; ++r) {
    const float inv = 1.0f / st.l[r];
    for (int64_t c = 0; c < d_model; ++c) out[r * d_model + c] = st.acc[r * d_model + c] * inv;
    lse[r] = st.m[r] + std::log(st.l[r]);
  }
}

// Items [begin, end) of one round, taken through `next` by whoever is running; `done` counts the finished ones.
struct Round {
  int64_t begin = 0, end = 0;
  std::atomic<int64_t> next{0}, done{0};
};

struct Work {
  const float *q, *k, *v;
  const uint16_t *q16 = nullptr, *k16 = nullptr, *v16 = nullptr;  // bfloat16 inputs, widened in round 0
  float *out, *lse;
  int64_t bh, n, d_model, n_pad, blocks_per_head;
  std::vector<float> kt;  // (bh, d_model, n_pad): each head's keys transposed, zero-padded to 16 keys
  std::vector<float> q32, v32;  // bfloat16 inputs: q and v widened, (bh, n, d_model)
  Round rounds[2];        // 0: one item per head (transpose its keys); 1: one per (head, query block)
  std::mutex mu;
  std::condition_variable finished;

  void transpose(int64_t h) {
    float* th = kt.data() + h * d_model * n_pad;
    const int64_t at = h * n * d_model;
    if (k16 == nullptr) {
      for (int64_t j = 0; j < n; ++j)
        for (int64_t d = 0; d < d_model; ++d) th[d * n_pad + j] = k[at + j * d_model + d];
      return;
    }
    for (int64_t j = 0; j < n; ++j)
      for (int64_t d = 0; d < d_model; ++d) th[d * n_pad + j] = widen(k16[at + j * d_model + d]);
    for (int64_t i = at; i < at + n * d_model; ++i) q32[i] = widen(q16[i]), v32[i] = widen(v16[i]);
  }

  void attend(int64_t item) {
    const int64_t h = item / blocks_per_head, blk = item % blocks_per_head;
    const int64_t row0 = blk * kQueryBlock, row1 = std::min(n, row0 + kQueryBlock);
    attend_rows(q + (h * n + row0) * d_model, kt.data() + h * d_model * n_pad, n_pad, v + h * n * d_model, n,
                d_model, static_cast<int>(row1 - row0), out + (h * n + row0) * d_model, lse + h * n + row0);
  }

  void drain(int which) {
    Round& round = rounds[which];
    for (;;) {
      const int64_t item = round.next.fetch_add(1);
      if (item >= round.end) return;
      which == 0 ? transpose(item) : attend(item);
      if (round.done.fetch_add(1) + 1 == round.end) {
        std::lock_guard<std::mutex> lock(mu);
        finished.notify_all();
      }
    }
  }

  void wait(int which) {
    std::unique_lock<std::mutex> lock(mu);
    finished.wait(lock, [&] { return rounds[which].done.load() >= rounds[which].end; });
  }
};

template <ffi::DataType T>
ffi::Error attention_impl(ffi::ThreadPool pool, ffi::Buffer<T> q, ffi::Buffer<T> k, ffi::Buffer<T> v,
                          ffi::ResultBuffer<ffi::F32> out, ffi::ResultBuffer<ffi::F32> lse) {
  auto dims = q.dimensions();  // (..., N, D): every leading axis is a batch of heads (vmap adds more)
  if (dims.size() < 3) return ffi::Error::InvalidArgument("attention: q must be (..., H, N, D)");
  const int64_t d_model = dims[dims.size() - 1], n = dims[dims.size() - 2];
  int64_t bh = 1;
  for (size_t i = 0; i + 2 < dims.size(); ++i) bh *= dims[i];
  if (d_model % 16 != 0 || d_model > kMaxHeadDim)
    return ffi::Error::InvalidArgument("attention: head_dim must be a multiple of 16, at most 128");
  auto work = std::make_shared<Work>();
  if constexpr (T == ffi::DataType::F32) {
    work->q = q.typed_data(), work->k = k.typed_data(), work->v = v.typed_data();
  } else {
    work->q16 = q.typed_data(), work->k16 = k.typed_data(), work->v16 = v.typed_data();
    work->q32.resize(bh * n * d_model), work->v32.resize(bh * n * d_model);
    work->q = work->q32.data(), work->k = nullptr, work->v = work->v32.data();
  }
  work->out = out->typed_data(), work->lse = lse->typed_data();
  work->bh = bh, work->n = n, work->d_model = d_model;
  work->n_pad = (work->n + 15) / 16 * 16;
  work->blocks_per_head = (work->n + kQueryBlock - 1) / kQueryBlock;
  work->kt.assign(work->bh * d_model * work->n_pad, 0.0f);
  work->rounds[0].end = work->bh;
  work->rounds[1].end = work->bh * work->blocks_per_head;
  const int64_t threads = std::max<int64_t>(0, pool.num_threads());
  for (int which : {0, 1}) {  // the transposes must be done before any query block reads them
    const int64_t helpers = std::min<int64_t>(threads, work->rounds[which].end - 1);
    for (int64_t t = 0; t < helpers; ++t) pool.Schedule([work, which] { work->drain(which); });
    work->drain(which);
    work->wait(which);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(VitjaxAttentionF32, attention_impl<ffi::DataType::F32>,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(VitjaxAttentionBF16, attention_impl<ffi::DataType::BF16>,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

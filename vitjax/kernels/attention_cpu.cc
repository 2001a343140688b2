// Fused multi-head softmax attention for XLA:CPU, registered with jax.ffi (vitjax/kernels/attention_ffi.py builds and
// loads it). Flash-style forward: per (batch, head) the keys are laid out for the score tiles once, then each
// block of query rows runs over the keys in blocks with an online softmax, so nothing N x N is ever in memory.
//
//   inputs  q (..., N, D) already scaled by 1/sqrt(D), k (..., N, D), v (..., N, D): float32, or bfloat16
//           (VitjaxAttentionBF16), leading axes (batch, heads, and any vmap adds) flattened into one
//   outputs out (..., N, D) float32, lse (..., N) float32 (each row's log-sum-exp, for the JAX backward)
//
// Vectorised with GCC vector extensions, W floats wide: 16 where the compiler targets AVX-512 (-march=native on
// such a CPU), else 8 (AVX2/FMA); D a multiple of 16. bfloat16 inputs take one of two paths, fixed at build:
// - with AVX512-BF16: q k^T and p v as bf16 dot products (vdpbf16ps, float32 accumulation); the products of two
//   bf16 numbers are exact in float32, and the probabilities are rounded to bf16 before they meet v, as the JAX
//   bf16 attention rounds them;
// - otherwise: widened exactly to float32 once per head, every product and sum in float32.
// vitjax_attention_isa() names the path this build runs. Work is (batch x head x query block) items shared
// through an atomic counter by the calling thread and tasks on XLA's intra-op thread pool: the caller never
// waits on a task that has not started, so a busy pool only means the caller does more of the work itself.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <utility>
#include <vector>

#if defined(__AVX512BF16__) && defined(__AVX512F__)
#include <immintrin.h>
#define VITJAX_DPBF16 1
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

#if defined(__AVX512F__)
constexpr int W = 16;  // floats per vector
constexpr int kRows = 12;  // query rows per micro-tile: 24 accumulators of the score tile (of 32 registers)
constexpr int kKeyBlock = 512;  // keys per online-softmax step (the fastest of 128-1024 on an AVX512-BF16 EPYC)
#else
constexpr int W = 8;
constexpr int kRows = 6;  // 12 accumulators (of 16 registers)
constexpr int kKeyBlock = 128;  // the fastest on an AVX2-only EPYC
#endif
constexpr int kTile = 2 * W;    // keys per score micro-tile, value columns per value micro-tile (divides kKeyBlock)
constexpr int kQueryBlock = 48; // query rows per work item (a multiple of kRows)
constexpr int kMaxHeadDim = 128;  // ViT-S: 64

typedef float vf __attribute__((vector_size(4 * W)));
typedef float vfu __attribute__((vector_size(4 * W), aligned(4)));  // unaligned loads and stores
typedef int32_t vi __attribute__((vector_size(4 * W)));

const char* isa_name() {
#if defined(VITJAX_DPBF16)
  return "avx512 + avx512-bf16 dot products";
#elif defined(__AVX512F__)
  return "avx512";
#elif defined(__AVX2__) && defined(__FMA__)
  return "avx2 + fma";
#else
  return "generic vectors";
#endif
}

inline vf load(const float* p) { return *reinterpret_cast<const vfu*>(p); }
inline void store(float* p, vf x) { *reinterpret_cast<vfu*>(p) = x; }
inline vf splat(float x) { return vf{} + x; }

// exp(x) for x <= 0 (scores minus their row maximum): 2^n * p(r), r = x - n ln2 in [-ln2/2, ln2/2], p its Taylor
// polynomial of degree 6 (relative error about 2e-7) or 4 (about 4e-5: for probabilities that are rounded to
// bf16, 2^-9, anyway); below -87 it is 0 as far as float32 is concerned.
template <int Degree>
inline vf exp_neg(vf x) {
  x = x < splat(-87.0f) ? splat(-87.0f) : x;
  vf t = x * splat(1.44269504088896341f) - splat(0.5f);
  vi n = __builtin_convertvector(t, vi);  // truncation toward 0 of a negative number: ceil, i.e. round(x log2 e)
  vf nf = __builtin_convertvector(n, vf);
  vf r = x - nf * splat(0.693145751953125f) - nf * splat(1.428606765330187e-06f);
  vf p = splat(4.1666665e-2f);
  if constexpr (Degree == 6) {
    p = splat(1.3888949e-3f);
    p = p * r + splat(8.3333414e-3f);
    p = p * r + splat(4.1666665e-2f);
  }
  p = p * r + splat(1.6666666e-1f);
  p = p * r + splat(0.5f);
  p = p * r + splat(1.0f);
  p = p * r + splat(1.0f);
  vi bits = (n + 127) << 23;
  vf scale;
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

inline float hmax(vf x) {
  float m = x[0];
  for (int i = 1; i < W; ++i) m = std::max(m, x[i]);
  return m;
}

inline vf vmax(vf a, vf b) { return a > b ? a : b; }

// Scores of keys from nk on (the zero padding of the last tile) become -inf; key0 is x's first key.
inline vf mask_padding(vf x, int key0, int nk) {
  if (key0 + W <= nk) return x;
  vi lane;
  for (int i = 0; i < W; ++i) lane[i] = key0 + i;
  return lane < nk ? x : splat(-INFINITY);
}

inline float hsum(vf x) {
  float s = 0.0f;
  for (int i = 0; i < W; ++i) s += x[i];
  return s;
}

// scores[r][j] = sum_d q[r][d] * kt[d][j] for R rows and the nkp keys (nk of them real, nkp a multiple of kTile)
// of a key block, kt (D, n_keys); row_max[r] = the row's largest score (the padding's are -inf).
template <int R>
void score_tile(const float* q, int64_t d_model, const float* kt, int64_t n_keys, int nk, int nkp, float* scores,
                float* row_max) {
  vf mx[R];
  for (int r = 0; r < R; ++r) mx[r] = splat(-INFINITY);
  for (int j = 0; j < nkp; j += kTile) {
    vf acc[R][2];
    for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = splat(0.0f);
    for (int64_t d = 0; d < d_model; ++d) {
      const float* kd = kt + d * n_keys + j;
      vf k0 = load(kd), k1 = load(kd + W);
      for (int r = 0; r < R; ++r) {
        vf qr = splat(q[r * d_model + d]);
        acc[r][0] += qr * k0;
        acc[r][1] += qr * k1;
      }
    }
    for (int r = 0; r < R; ++r)
      for (int u = 0; u < 2; ++u) {
        const vf x = mask_padding(acc[r][u], j + u * W, nk);
        store(scores + r * kKeyBlock + j + u * W, x);
        mx[r] = vmax(mx[r], x);
      }
  }
  for (int r = 0; r < R; ++r) row_max[r] = hmax(mx[r]);
}

// acc[r][c0:c0+V*W] += sum_j p[r][j] * v[j][c0:c0+V*W] for R rows and nk keys of the block.
template <int R, int V>
void value_cols(const float* p, const float* v, int64_t d_model, int nk, float* acc, int64_t c0) {
  vf a[R][V];
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < V; ++u) a[r][u] = load(acc + r * d_model + c0 + u * W);
  for (int j = 0; j < nk; ++j) {
    vf vj[V];
    for (int u = 0; u < V; ++u) vj[u] = load(v + j * d_model + c0 + u * W);
    for (int r = 0; r < R; ++r) {
      vf pr = splat(p[r * kKeyBlock + j]);
      for (int u = 0; u < V; ++u) a[r][u] += pr * vj[u];
    }
  }
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < V; ++u) store(acc + r * d_model + c0 + u * W, a[r][u]);
}

#if defined(VITJAX_DPBF16)
// The bf16 layouts, written once per head: K as (D/2, n_keys, 2) and V as (n_keys/2, D, 2), pairs along the axis
// each dot product sums over, so one 32-bit broadcast of a (q or p) pair meets 16 keys or 16 columns.
inline __m512bh pairs(const uint16_t* p) { return (__m512bh)_mm512_loadu_si512(p); }
inline __m512bh splat_pair(const uint16_t* p) {
  int32_t bits;
  std::memcpy(&bits, p, sizeof bits);
  return (__m512bh)_mm512_set1_epi32(bits);
}

template <int R>
void score_tile(const uint16_t* q, int64_t d_model, const uint16_t* kp, int64_t n_keys, int nk, int nkp,
                float* scores, float* row_max) {
  vf mx[R];
  for (int r = 0; r < R; ++r) mx[r] = splat(-INFINITY);
  for (int j = 0; j < nkp; j += kTile) {
    __m512 acc[R][2];
    for (int r = 0; r < R; ++r) acc[r][0] = acc[r][1] = _mm512_setzero_ps();
    for (int64_t d = 0; d < d_model; d += 2) {
      const uint16_t* kd = kp + (d / 2 * n_keys + j) * 2;
      __m512bh k0 = pairs(kd), k1 = pairs(kd + 2 * W);
      for (int r = 0; r < R; ++r) {
        __m512bh qr = splat_pair(q + r * d_model + d);
        acc[r][0] = _mm512_dpbf16_ps(acc[r][0], qr, k0);
        acc[r][1] = _mm512_dpbf16_ps(acc[r][1], qr, k1);
      }
    }
    for (int r = 0; r < R; ++r)
      for (int u = 0; u < 2; ++u) {
        const vf x = mask_padding(reinterpret_cast<vf&>(acc[r][u]), j + u * W, nk);
        store(scores + r * kKeyBlock + j + u * W, x);
        mx[r] = vmax(mx[r], x);
      }
  }
  for (int r = 0; r < R; ++r) row_max[r] = hmax(mx[r]);
}

// 16 probabilities rounded to bf16 (round to nearest even).
inline void store_probs(uint16_t* p, vf e) {
  const __m256bh h = _mm512_cvtneps_pbh(reinterpret_cast<__m512&>(e));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(p), reinterpret_cast<const __m256i&>(h));
}

// p16 (R, kKeyBlock) bf16 probabilities, nk rounded up to even (the padded key is 0 in p16 and in vp).
template <int R, int V>
void value_cols(const uint16_t* p16, const uint16_t* vp, int64_t d_model, int nk, float* acc, int64_t c0) {
  __m512 a[R][V];
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < V; ++u) a[r][u] = _mm512_loadu_ps(acc + r * d_model + c0 + u * W);
  for (int j = 0; j < nk; j += 2) {
    __m512bh vj[V];
    for (int u = 0; u < V; ++u) vj[u] = pairs(vp + (j / 2 * d_model + c0 + u * W) * 2);
    for (int r = 0; r < R; ++r) {
      __m512bh pr = splat_pair(p16 + r * kKeyBlock + j);
      for (int u = 0; u < V; ++u) a[r][u] = _mm512_dpbf16_ps(a[r][u], pr, vj[u]);
    }
  }
  for (int r = 0; r < R; ++r)
    for (int u = 0; u < V; ++u) _mm512_storeu_ps(acc + r * d_model + c0 + u * W, a[r][u]);
}
#endif

// The value step over all D columns (a multiple of 16: kTile-wide micro-tiles, then one of W if D % kTile), for
// float32 probabilities and values or (the dot-product path) their bf16 layouts.
template <int R, typename P, typename V>
void value_tile(const P* p, const V* v, int64_t d_model, int nk, float* acc) {
  int64_t c = 0;
  for (; c + kTile <= d_model; c += kTile) value_cols<R, 2>(p, v, d_model, nk, acc, c);
  for (; c < d_model; c += W) value_cols<R, 1>(p, v, d_model, nk, acc, c);
}

// Online-softmax state of a work item's query rows: running max, running sum, unnormalised output.
struct RowState {
  float m[kQueryBlock], l[kQueryBlock];
  alignas(64) float acc[kQueryBlock * kMaxHeadDim];
};

inline void store_probs(float* p, vf e) { store(p, e); }

// One row's softmax step over a key block's scores s[0:nkp] (padding -inf), whose largest is block_max: writes
// the exponentials to p (in place over s, or as bf16), updates the row's max and sum, rescales its output.
template <int Degree, typename P>
inline void softmax_step(const float* s, P* p, int nkp, float block_max, RowState& st, int row, int64_t d_model) {
  float& m = st.m[row];
  const float m_new = std::max(m, block_max);
  const float rescale = m == -INFINITY ? 0.0f : std::exp(m - m_new);
  vf sum = splat(0.0f);
  for (int j = 0; j < nkp; j += W) {
    const vf e = exp_neg<Degree>(load(s + j) - splat(m_new));
    store_probs(p + j, e);
    sum += e;
  }
  st.l[row] = st.l[row] * rescale + hsum(sum);
  m = m_new;
  if (rescale != 1.0f) {
    float* a = st.acc + row * d_model;
    for (int64_t c = 0; c < d_model; c += W) store(a + c, load(a + c) * splat(rescale));
  }
}

// One key block for R query rows (from row `r0` of the item): scores, softmax update, value accumulation. T is
// float (kt (D, n_pad), v (N, D)) or, on the bf16 dot-product path, uint16_t (the pair layouts above).
template <int R, typename T>
void attend_block(const T* q, const T* kt, int64_t n_pad, const T* v, int64_t d_model, int nk, RowState& st,
                  int r0) {
  alignas(64) float scores[R * kKeyBlock];
  float row_max[R];
  const int nkp = (nk + kTile - 1) / kTile * kTile;  // keys are zero-padded to kTile; the padded scores are masked
  score_tile<R>(q, d_model, kt, n_pad, nk, nkp, scores, row_max);
  if constexpr (sizeof(T) == 4) {
    for (int r = 0; r < R; ++r)
      softmax_step<6>(scores + r * kKeyBlock, scores + r * kKeyBlock, nkp, row_max[r], st, r0 + r, d_model);
    value_tile<R>(scores, v, d_model, nk, st.acc + r0 * d_model);
  } else {
#if defined(VITJAX_DPBF16)
    alignas(64) uint16_t p16[R * kKeyBlock];
    for (int r = 0; r < R; ++r)
      softmax_step<4>(scores + r * kKeyBlock, p16 + r * kKeyBlock, nkp, row_max[r], st, r0 + r, d_model);
    value_tile<R>(p16, v, d_model, (nk + 1) / 2 * 2, st.acc + r0 * d_model);
#endif
  }
}

template <typename T>
using BlockFn = void (*)(const T*, const T*, int64_t, const T*, int64_t, int, RowState&, int);

template <typename T, int... Rs>
constexpr BlockFn<T> block_fn(int rows, std::integer_sequence<int, Rs...>) {
  constexpr BlockFn<T> fns[] = {nullptr, attend_block<Rs + 1, T>...};
  return fns[rows];
}

// `rows` (<= kQueryBlock) query rows against all keys, key block by key block: each block of K and V (2 x 32 KB
// at head_dim 64 in float32 with 128 keys, 2 x 128 KB with 512) is read from cache by every micro-tile of the
// item, not streamed from memory once per tile. Element offsets of key k0: k0 in kt's rows (float) or k0 pairs
// (bf16), k0 * D in v (both layouts).
template <typename T>
void attend_rows(const T* q, const T* kt, int64_t n_pad, const T* v, int64_t n, int64_t d_model, int rows,
                 float* out, float* lse) {
  RowState st;
  for (int r = 0; r < rows; ++r) st.m[r] = -INFINITY, st.l[r] = 0.0f;
  std::fill(st.acc, st.acc + rows * d_model, 0.0f);
  constexpr int64_t per_key = sizeof(T) == 4 ? 1 : 2;
  for (int64_t k0 = 0; k0 < n; k0 += kKeyBlock) {
    const int nk = static_cast<int>(std::min<int64_t>(kKeyBlock, n - k0));
    for (int r0 = 0; r0 < rows; r0 += kRows) {
      const int tile = std::min(kRows, rows - r0);
      block_fn<T>(tile, std::make_integer_sequence<int, kRows>{})(q + r0 * d_model, kt + k0 * per_key, n_pad,
                                                                  v + k0 * d_model, d_model, nk, st, r0);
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
  const uint16_t *q16 = nullptr, *k16 = nullptr, *v16 = nullptr;  // bfloat16 inputs
  float *out, *lse;
  int64_t bh, n, d_model, n_pad, blocks_per_head;
  bool dot16 = false;     // bf16 inputs on the dot-product path: kp and vp, no widening
  std::unique_ptr<float[]> kt;  // (bh, D, n_pad): each head's keys transposed, zero-padded to kTile keys
  std::vector<float> q32, v32;  // bf16 inputs on the widening path: q and v widened, (bh, n, D)
  std::unique_ptr<uint16_t[]> kp, vp;  // the dot-product path: (bh, D/2, n_pad, 2), (bh, n_pad/2, D, 2)
  Round rounds[2];        // 0: one item per head (lay out its keys); 1: one per (head, query block)
  std::mutex mu;
  std::condition_variable finished;

  void layout(int64_t h) {
    const int64_t at = h * n * d_model;
    if (dot16) {
      // 32-bit words: a (d, d+1) pair of one key's k, or one column's v of a (j, j+1) pair of keys.
      uint32_t* kh = reinterpret_cast<uint32_t*>(kp.get()) + h * d_model / 2 * n_pad;
      uint32_t* vh = reinterpret_cast<uint32_t*>(vp.get()) + h * d_model / 2 * n_pad;
      const int64_t pairs = d_model / 2;
      for (int64_t j = 0; j < n; ++j) {
        uint32_t row[kMaxHeadDim / 2];
        std::memcpy(row, k16 + at + j * d_model, d_model * sizeof(uint16_t));
        for (int64_t p = 0; p < pairs; ++p) kh[p * n_pad + j] = row[p];
      }
      for (int64_t p = 0; p < pairs; ++p) std::fill(kh + p * n_pad + n, kh + (p + 1) * n_pad, 0u);
      for (int64_t j = 0; j < n_pad; j += 2) {
        const uint16_t* v0 = v16 + at + j * d_model;
        uint32_t* out = vh + j / 2 * d_model;
        if (j + 1 < n) {
          for (int64_t d = 0; d < d_model; ++d) out[d] = v0[d] | static_cast<uint32_t>(v0[d + d_model]) << 16;
        } else if (j < n) {
          for (int64_t d = 0; d < d_model; ++d) out[d] = v0[d];
        } else {
          std::fill(out, out + d_model, 0u);
        }
      }
      return;
    }
    float* th = kt.get() + h * d_model * n_pad;
    for (int64_t d = 0; d < d_model; ++d) std::fill(th + d * n_pad + n, th + (d + 1) * n_pad, 0.0f);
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
    const int rows = static_cast<int>(row1 - row0);
    float* o = out + (h * n + row0) * d_model;
    float* l = lse + h * n + row0;
#if defined(VITJAX_DPBF16)
    if (dot16) {
      attend_rows(q16 + (h * n + row0) * d_model, kp.get() + h * d_model * n_pad, n_pad,
                  vp.get() + h * d_model * n_pad, n, d_model, rows, o, l);
      return;
    }
#endif
    attend_rows(q + (h * n + row0) * d_model, kt.get() + h * d_model * n_pad, n_pad, v + h * n * d_model, n,
                d_model, rows, o, l);
  }

  void drain(int which) {
    Round& round = rounds[which];
    for (;;) {
      const int64_t item = round.next.fetch_add(1);
      if (item >= round.end) return;
      which == 0 ? layout(item) : attend(item);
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
  work->bh = bh, work->n = n, work->d_model = d_model;
  work->n_pad = (n + kTile - 1) / kTile * kTile;
  work->blocks_per_head = (n + kQueryBlock - 1) / kQueryBlock;
  if constexpr (T == ffi::DataType::F32) {
    work->q = q.typed_data(), work->k = k.typed_data(), work->v = v.typed_data();
  } else {
    work->q16 = reinterpret_cast<const uint16_t*>(q.typed_data());
    work->k16 = reinterpret_cast<const uint16_t*>(k.typed_data());
    work->v16 = reinterpret_cast<const uint16_t*>(v.typed_data());
#if defined(VITJAX_DPBF16)
    work->dot16 = true;
    work->kp.reset(new uint16_t[bh * d_model * work->n_pad]);  // uninitialised: layout() writes all of it
    work->vp.reset(new uint16_t[bh * d_model * work->n_pad]);
#else
    work->q32.resize(bh * n * d_model), work->v32.resize(bh * n * d_model);
    work->q = work->q32.data(), work->k = nullptr, work->v = work->v32.data();
#endif
  }
  if (!work->dot16) work->kt.reset(new float[bh * d_model * work->n_pad]);
  work->out = out->typed_data(), work->lse = lse->typed_data();
  work->rounds[0].end = bh;
  work->rounds[1].end = bh * work->blocks_per_head;
  const int64_t threads = std::max<int64_t>(0, pool.num_threads());
  for (int which : {0, 1}) {  // the layouts must be done before any query block reads them
    const int64_t helpers = std::min<int64_t>(threads, work->rounds[which].end - 1);
    for (int64_t t = 0; t < helpers; ++t) pool.Schedule([work, which] { work->drain(which); });
    work->drain(which);
    work->wait(which);
  }
  return ffi::Error::Success();
}

}  // namespace

extern "C" const char* vitjax_attention_isa() { return isa_name(); }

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

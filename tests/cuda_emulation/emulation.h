// Just enough of CUDA to run dp_jax/unet_kernels.cu on the CPU with g++ (C++20), for tests: one std::thread per
// CUDA thread, the blocks of a launch one after another (so a function's static arrays are its block's shared
// memory), std::barrier for __syncthreads and __syncwarp, warp shuffles through a per-warp exchange, WMMA fragments
// as whole 16x16 float tiles that each thread of a warp computes alike, ldmatrix and mma.m16n8k16 in the register
// layouts PTX documents (lanes exchange their registers), bf16 and f16 (g++'s _Float16) rounded to nearest even,
// and cp.async
// copies queued per thread and done at the cp_wait that the PTX semantics require (so a stage read before its
// wait reads stale data, as on the GPU). Force-included before the kernel source (g++ -include).
#pragma once
#define UNET_CUDA_EMULATION 1

#include <algorithm>
#include <atomic>
#include <barrier>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <deque>
#include <memory>
#include <thread>
#include <tuple>
#include <utility>
#include <vector>

#define __global__
#define __device__
#define __forceinline__ inline
#define __restrict__ __restrict
#define __launch_bounds__(...)
#define __shared__ static

struct dim3 {
  unsigned x = 1, y = 1, z = 1;
};
struct float4 {
  float x, y, z, w;
};
struct uint2 {
  unsigned x, y;
};
inline float4 make_float4(float x, float y, float z, float w) { return {x, y, z, w}; }
inline unsigned __byte_perm(unsigned x, unsigned y, unsigned s) {  // byte n of the result: byte (s >> 4n) & 7 of y:x
  const uint64_t both = static_cast<uint64_t>(y) << 32 | x;
  unsigned r = 0;
  for (int n = 0; n < 4; ++n) r |= static_cast<unsigned>((both >> (8 * ((s >> (4 * n)) & 7))) & 0xFF) << (8 * n);
  return r;
}

namespace emu {
inline dim3 grid_dim, block_dim, block_idx;
inline thread_local dim3 thread_idx;
inline thread_local std::barrier<>* block_barrier;
inline thread_local std::barrier<>* warp_barrier;
inline thread_local float* warp_slots;  // 32 floats per warp
inline thread_local uint32_t* warp_words;  // 32 x 16 words per warp: the lanes' registers for ldmatrix and mma
alignas(128) inline unsigned char dynamic_smem[232448];
struct Copy {
  void* dst;
  const void* src;
};
inline thread_local std::vector<Copy> open_group;
inline thread_local std::deque<std::vector<Copy>> committed;
}  // namespace emu

#define gridDim emu::grid_dim
#define blockDim emu::block_dim
#define blockIdx emu::block_idx
#define threadIdx emu::thread_idx
#define DYNAMIC_SHARED(name) unsigned char* name = emu::dynamic_smem

inline void __syncthreads() { emu::block_barrier->arrive_and_wait(); }
inline void __syncwarp() { emu::warp_barrier->arrive_and_wait(); }
inline float __shfl_down_sync(unsigned, float v, int offset) {
  const int lane = threadIdx.x % 32, width = std::min<int>(32, blockDim.x);
  emu::warp_slots[lane] = v;
  __syncwarp();
  const float r = lane + offset < width ? emu::warp_slots[lane + offset] : v;
  __syncwarp();
  return r;
}
template <typename T>
inline T __ldg(const T* p) { return *p; }
inline float __expf(float x) { return std::exp(x); }
inline float rsqrtf(float x) { return 1.f / std::sqrt(x); }
using std::fmaxf;
using std::fminf;
using std::min;
inline float atomicAdd(float* p, float v) { return std::atomic_ref<float>(*p).fetch_add(v); }

// cp.async: a copy joins this thread's open group; commit closes it; wait<N> completes all but the N newest groups.
inline void cp_async16(void* smem, const void* gmem) { emu::open_group.push_back({smem, gmem}); }
inline void cp_commit() {
  emu::committed.push_back(std::move(emu::open_group));
  emu::open_group.clear();
}
template <int N>
inline void cp_wait() {
  while (static_cast<int>(emu::committed.size()) > N) {
    for (const auto& c : emu::committed.front()) std::memcpy(c.dst, c.src, 16);
    emu::committed.pop_front();
  }
}
inline void pdl_launch_dependents() {}
inline void pdl_wait() {}

struct __half {
  _Float16 value;
};
inline __half __float2half_rn(float f) { return {static_cast<_Float16>(f)}; }
inline float f16_half(uint32_t word, int upper) {  // the f16 in bits 16 * upper .. of word
  const uint16_t bits = static_cast<uint16_t>(word >> (16 * upper));
  _Float16 h;
  std::memcpy(&h, &bits, 2);
  return static_cast<float>(h);
}
inline unsigned sub_f16x2(unsigned a, unsigned b) {
  unsigned d = 0;
  for (int e = 0; e < 2; ++e) {
    const _Float16 r = static_cast<_Float16>(f16_half(a, e) - f16_half(b, e));
    uint16_t bits;
    std::memcpy(&bits, &r, 2);
    d |= static_cast<unsigned>(bits) << (16 * e);
  }
  return d;
}

struct __nv_bfloat16 {
  uint16_t bits;
  operator float() const {
    uint32_t u = static_cast<uint32_t>(bits) << 16;
    float f;
    std::memcpy(&f, &u, 4);
    return f;
  }
};
inline __nv_bfloat16 __float2bfloat16(float f) {  // round to nearest even (no NaNs here)
  uint32_t u;
  std::memcpy(&u, &f, 4);
  u += 0x7fffu + ((u >> 16) & 1u);
  return {static_cast<uint16_t>(u >> 16)};
}

namespace nvcuda::wmma {
struct matrix_a {};
struct matrix_b {};
struct accumulator {};
struct row_major {};
enum layout_t { mem_row_major };
template <typename Use, int M, int N, int K, typename T, typename Layout = void>
struct fragment {
  float v[16][16];
};
template <typename F>
inline void fill_fragment(F& f, float x) {
  for (auto& row : f.v) std::fill(row, row + 16, x);
}
template <typename F, typename T>
inline void load_matrix_sync(F& f, const T* p, unsigned ldm) {
  for (int r = 0; r < 16; ++r)
    for (int c = 0; c < 16; ++c) f.v[r][c] = static_cast<float>(p[r * ldm + c]);
}
template <typename D, typename A, typename B>
inline void mma_sync(D& d, const A& a, const B& b, const D& c) {
  D out;
  for (int r = 0; r < 16; ++r)
    for (int col = 0; col < 16; ++col) {
      float s = c.v[r][col];
      for (int k = 0; k < 16; ++k) s += a.v[r][k] * b.v[k][col];
      out.v[r][col] = s;
    }
  d = out;
}
template <typename F>
inline void store_matrix_sync(float* p, const F& f, unsigned ldm, layout_t) {
  for (int r = 0; r < 16; ++r)
    for (int c = 0; c < 16; ++c) p[r * ldm + c] = f.v[r][c];
}
}  // namespace nvcuda::wmma

// ldmatrix and mma.m16n8k16 as PTX defines their register layouts: each lane posts its operands in the warp's
// words, and after a warp barrier reads what its own registers receive.
inline void ldmatrix_x4(unsigned r[4], const void* row) {
  const int lane = threadIdx.x % 32;
  std::memcpy(emu::warp_words + 2 * lane, &row, sizeof row);
  __syncwarp();
  for (int m = 0; m < 4; ++m) {
    const uint16_t* src;
    std::memcpy(&src, emu::warp_words + 2 * (8 * m + lane / 4), sizeof src);
    r[m] = src[2 * (lane % 4)] | static_cast<unsigned>(src[2 * (lane % 4) + 1]) << 16;
  }
  __syncwarp();
}
inline void mma_16816(float d[4], const unsigned a[4], unsigned b0, unsigned b1) {
  const int lane = threadIdx.x % 32;
  uint32_t* mine = emu::warp_words + 16 * lane;
  for (int i = 0; i < 4; ++i) mine[i] = a[i];
  mine[4] = b0, mine[5] = b1;
  __syncwarp();
  float A[16][16], B[16][8];
  for (int l = 0; l < 32; ++l) {
    const uint32_t* w = emu::warp_words + 16 * l;
    const int g = l / 4, c = 2 * (l % 4);
    for (int e = 0; e < 2; ++e) {
      A[g][c + e] = f16_half(w[0], e), A[g + 8][c + e] = f16_half(w[1], e);
      A[g][c + 8 + e] = f16_half(w[2], e), A[g + 8][c + 8 + e] = f16_half(w[3], e);
      B[c + e][g] = f16_half(w[4], e), B[c + 8 + e][g] = f16_half(w[5], e);
    }
  }
  __syncwarp();
  const int g = lane / 4, c = 2 * (lane % 4);
  for (int i = 0; i < 4; ++i) {
    const int row = g + 8 * (i / 2), col = c + i % 2;
    for (int kk = 0; kk < 16; ++kk) d[i] += A[row][kk] * B[kk][col];
  }
}

// unet_kernels.cu's shared-memory fragment load (wmma.load ... .shared in PTX there).
template <typename F>
inline void load_shared(F& f, const __nv_bfloat16* p, unsigned ldm, bool) {
  nvcuda::wmma::load_matrix_sync(f, p, ldm);
}

namespace emu {
// Runs kernel(args...) over grid x block threads; args[i] points at the i-th argument's value.
template <typename... A, size_t... I>
void launch(void (*kernel)(A...), dim3 grid, dim3 block, void** args, std::index_sequence<I...>) {
  const std::tuple<A...> values{*static_cast<A*>(args[I])...};
  grid_dim = grid, block_dim = block;
  const unsigned n = block.x, warps = (n + 31) / 32;
  for (unsigned by = 0; by < grid.y; ++by)
    for (unsigned bx = 0; bx < grid.x; ++bx) {
      block_idx = {bx, by, 0};
      std::barrier<> block_sync(n);
      std::vector<std::unique_ptr<std::barrier<>>> warp_sync;
      for (unsigned w = 0; w < warps; ++w) warp_sync.push_back(std::make_unique<std::barrier<>>(std::min(32u, n - 32 * w)));
      std::vector<float> slots(32 * warps);
      std::vector<uint32_t> words(512 * warps);
      std::vector<std::thread> threads;
      for (unsigned t = 0; t < n; ++t)
        threads.emplace_back([&, t] {
          thread_idx = {t, 0, 0};
          block_barrier = &block_sync;
          warp_barrier = warp_sync[t / 32].get();
          warp_slots = slots.data() + 32 * (t / 32);
          warp_words = words.data() + 512 * (t / 32);
          std::apply(kernel, values);
          cp_wait<0>();
        });
      for (auto& th : threads) th.join();
    }
}
}  // namespace emu

// extern "C" emu_<kernel>(grid x, grid y, block x, args): the launch the test's fake CuPy calls through ctypes.
#define EMU_EXPORT(name)                                                                        \
  extern "C" void emu_##name(unsigned gx, unsigned gy, unsigned bx, void** args) {              \
    emu::launch(name, dim3{gx, gy, 1}, dim3{bx, 1, 1}, args, std::make_index_sequence<emu::arity(name)>{}); \
  }
namespace emu {
template <typename... A>
constexpr size_t arity(void (*)(A...)) {
  return sizeof...(A);
}
}  // namespace emu

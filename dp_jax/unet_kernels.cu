// One convolution of the batch-1 U-Net denoising step (dp_jax/unet_kernels.py): a split-K tensor-core product
// whose prologue builds its own input slice.
//
// Every activation is a float32 (16, C) buffer of sums (rows at or past the layer's length are zero). A block owns
// 16 * NW output channels and k_slice input channels. Before it reads any activation it starts copying its first
// weight tiles (they depend on nothing), then computes the GroupNorm statistics of the groups its slice touches,
// builds the slice of the input (normalize, Mish, FiLM, residual add) in shared memory, and multiplies it
// tap by tap with the streamed (k, 16, 16 * NW) weight tiles: warp w owns 16 output channels (bf16 weights through
// WMMA on a bf16 slice; int8 weights, stored biased by 128, through mma.m16n8k16 on an f16 slice, each lane reading
// its own B fragments from the staged tile and widening them to f16 in registers). Partial sums go to the output
// with atomicAdd (the output is zeroed before the step); the first split adds the bias. A launch may carry a
// second convolution of the same input (a residual block's 1x1 residual one): its column tiles follow the first's.
//
// The layer's description is a row of int64 (the D_* indices) so that the host needs no struct layout.
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <mma.h>

using namespace nvcuda;

template <bool INT8> struct WeightType { using type = __nv_bfloat16; };
template <> struct WeightType<true> { using type = unsigned char; };
// The input slice's type: bf16 beside bf16 weights; f16 beside int8 ones (exact for the weights, 3 more mantissa
// bits for the activations, and a cheaper widening), saturated at f16's largest finite value.
template <bool INT8> struct ActType { using type = __nv_bfloat16; };
template <> struct ActType<true> { using type = __half; };
__device__ __forceinline__ __nv_bfloat16 to_act(float x, __nv_bfloat16*) { return __float2bfloat16(x); }
__device__ __forceinline__ __half to_act(float x, __half*) {
  return __float2half_rn(fminf(fmaxf(x, -65504.f), 65504.f));
}

// PADR (shared rows before input row 0), AROWS (shared input rows), STAGES (weight tiles in flight per block),
// MAXK (taps at most), SRC_LEN and the D_* indices of the description row come from the host
// (unet_kernels.cuda_defines), which prepends them to this source, with MIN_BLOCKS (the 8-warp kernels' register
// budget: registers for that many blocks an SM). SKIP (0 but when profiling) leaves parts out so that timing a
// launch without them says what they cost; its outputs are then wrong: bit 1 the prologue (GroupNorm statistics
// and the input build), bit 2 the products (and int8 widening), bit 4 the atomic adds into the output.

// The PTX the kernels use, in helpers that tests/cuda_emulation/emulation.h replaces to run this file on the CPU.
#ifndef UNET_CUDA_EMULATION
#define DYNAMIC_SHARED(name) extern __shared__ __align__(128) unsigned char name[]
__device__ __forceinline__ void cp_async16(void* smem, const void* gmem) {
  unsigned s = static_cast<unsigned>(__cvta_generic_to_shared(smem));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(s), "l"(gmem));
}
__device__ __forceinline__ void cp_commit() { asm volatile("cp.async.commit_group;\n" ::); }
template <int N>
__device__ __forceinline__ void cp_wait() { asm volatile("cp.async.wait_group %0;\n" ::"n"(N)); }
// Programmatic dependent launch: let the next launch start, then wait for the previous one's results (no-ops
// when launched without programmatic stream serialization).
__device__ __forceinline__ void pdl_launch_dependents() { asm volatile("griddepcontrol.launch_dependents;\n" ::); }
__device__ __forceinline__ void pdl_wait() { asm volatile("griddepcontrol.wait;\n" ::: "memory"); }
// A WMMA fragment (16 x 16 bf16, row-major, ldm in elements) from shared memory: the wmma API's generic load
// compiles to generic LD.E loads here, the .shared form to shared-memory ones.
template <typename Frag>
__device__ __forceinline__ void load_shared(Frag& f, const __nv_bfloat16* p, unsigned ldm, bool is_a) {
  const unsigned s = static_cast<unsigned>(__cvta_generic_to_shared(p));
  unsigned* r = reinterpret_cast<unsigned*>(f.x);
  if (is_a)
    asm volatile("wmma.load.a.sync.aligned.row.m16n16k16.shared.bf16 {%0, %1, %2, %3}, [%4], %5;\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3]) : "r"(s), "r"(ldm));
  else
    asm volatile("wmma.load.b.sync.aligned.row.m16n16k16.shared.bf16 {%0, %1, %2, %3}, [%4], %5;\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3]) : "r"(s), "r"(ldm));
}
// ldmatrix x4: lane i gives the address of row i % 8 of 8 x 8 16-bit matrix i / 8 (16 bytes, 16-byte aligned);
// r[m] receives the two elements (lane / 4, 2 (lane % 4) + {0, 1}) of matrix m.
__device__ __forceinline__ void ldmatrix_x4(unsigned r[4], const void* row) {
  const unsigned s = static_cast<unsigned>(__cvta_generic_to_shared(row));
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3]) : "r"(s));
}
// d += A B for a 16 x 16 f16 A (row-major fragment a), a 16 x 8 f16 B (column fragment b0, b1) and a 16 x 8 float
// d, in the register layouts of PTX's mma.m16n8k16 (lane / 4 and lane % 4 pick the rows and column pairs).
__device__ __forceinline__ void mma_16816(float d[4], const unsigned a[4], unsigned b0, unsigned b1) {
  asm volatile("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, {%8, %9}, "
               "{%0, %1, %2, %3};\n"
               : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
               : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}
// a - b on two f16 pairs.
__device__ __forceinline__ unsigned sub_f16x2(unsigned a, unsigned b) {
  unsigned d;
  asm("sub.f16x2 %0, %1, %2;\n" : "=r"(d) : "r"(a), "r"(b));
  return d;
}
#endif

// Four int8 weights stored biased (one word, byte 0 first, each byte q + 128) as two f16 pairs, exactly: a byte
// permute puts each byte in the mantissa of f16 1024 (giving 1024 + q + 128), one subtraction per pair takes 1152 off.
__device__ __forceinline__ void widen_biased(unsigned word, unsigned& lo, unsigned& hi) {
  lo = sub_f16x2(__byte_perm(word, 0x64646464u, 0x4140), 0x64806480u);
  hi = sub_f16x2(__byte_perm(word, 0x64646464u, 0x4342), 0x64806480u);
}

__device__ __forceinline__ float mish(float x) {  // x * tanh(softplus(x)) with one exp, as unet1d.mish
  float n = __expf(fminf(x, 20.f));
  float p = n * (n + 2.f);
  return x * p / (p + 2.f);
}

template <typename T>
__device__ __forceinline__ T* ptr(const long long* __restrict__ d, int i) {
  return reinterpret_cast<T*>(static_cast<size_t>(__ldg(d + i)));
}
__device__ __forceinline__ int val(const long long* __restrict__ d, int i) { return static_cast<int>(__ldg(d + i)); }

template <int NW, bool INT8>
__device__ void conv_body(const long long* __restrict__ desc) {
  constexpr int NTILE = 16 * NW;
  // Shared row pitch of a bf16 weight tile: 16 bytes over a multiple of 128, so that 8 consecutive rows fall in
  // different banks (ldmatrix without conflicts); 16-row tiles stay 32-byte aligned, as wmma.load needs.
  constexpr int BLD = NTILE + 8;
  using Weight = typename WeightType<INT8>::type;
  using Act = typename ActType<INT8>::type;
  DYNAMIC_SHARED(smem);
  __shared__ float stats[2][8];
  __shared__ float red[2][32];

  const long long* __restrict__ d = desc;
  // Column tiles from D_NX0 on belong to a second convolution of the same input, a residual block's 1x1 one
  // (unet_kernels.residual_groups): its own weights, bias, scale and output, one tap at offset 0.
  const bool second = blockIdx.x >= val(d, D_NX0);
  const int bx = second ? blockIdx.x - val(d, D_NX0) : blockIdx.x;  // the column tile within its convolution
  const Weight* w = ptr<const Weight>(d, second ? D_W2 : D_W);
  const int cin = val(d, D_CIN), cin_pad = val(d, D_CIN_PAD), cout = val(d, second ? D_COUT2 : D_COUT);
  const int k = second ? 1 : val(d, D_K), t_in = val(d, D_TIN), t_out = val(d, D_TOUT), k_slice = val(d, D_KSLICE);
  // Shared row pitch of the input slice: int8's ldmatrix rows 16 bytes over a multiple of 128 (8 rows in different
  // banks); bf16's wmma.load rows 32-byte aligned.
  const int ald = k_slice + (INT8 ? 8 : 16);
  Act* As = reinterpret_cast<Act*>(smem);
  float* Ps = reinterpret_cast<float*>(As + AROWS * ald);  // the slice's GroupNorm scale and bias, FiLM scale and shift
  __nv_bfloat16* Bs = reinterpret_cast<__nv_bfloat16*>(Ps + 4 * k_slice);  // bf16: the stages; int8: room for the
  // partial sums, then the stages
  unsigned char* Qs = reinterpret_cast<unsigned char*>(Bs) + NW * 2048;
  const int n0 = bx * NTILE, gc0 = blockIdx.y * k_slice, chunks = k_slice / 16;

  // The weights are stored tile by tile (unet_kernels.pack_tiles; int8: pack_fragments, the same tiles with each
  // lane's B fragments side by side): the k * 16 * NTILE tile of column tile bx and input chunk c starts at
  // element (bx * cin_pad / 16 + c) * k * 16 * NTILE, so a stage is one contiguous read and a block streams one
  // contiguous range.
  const Weight* w_block = w + (static_cast<size_t>(bx) * (cin_pad / 16) + gc0 / 16) * k * 16 * NTILE;
  auto load_stage = [&](int chunk, int buf) {
    constexpr int PER = 16 / sizeof(Weight), PIECES = NTILE / PER;  // 16-byte pieces per tile row
    const int total = k * 16 * PIECES;
    const Weight* tile = w_block + static_cast<size_t>(chunk) * total * PER;
    for (int i = threadIdx.x; i < total; i += blockDim.x) {  // bf16: piece i is in tile row i / PIECES (tap * 16 +
      // channel), stored at pitch BLD; int8: the fragments as they come
      if constexpr (INT8)
        cp_async16(Qs + buf * MAXK * 16 * NTILE + i * 16, tile + i * PER);
      else
        cp_async16(Bs + (buf * MAXK * 16 + i / PIECES) * BLD + (i % PIECES) * PER, tile + i * PER);
    }
  };
#pragma unroll
  for (int s = 0; s < STAGES - 1; ++s) {
    if (s < chunks) load_stage(s, s);
    cp_commit();
  }
  // The source holding this block's slice (a slice never straddles two).
  int src = 0, c_base = 0;
  if (val(d, D_NSRC) == 2 && gc0 >= val(d, SRC_LEN - 1)) src = 1, c_base = val(d, SRC_LEN - 1);
  const long long* s = d + src * SRC_LEN;
  const float* x = ptr<const float>(s, 0);
  const float* gamma = ptr<const float>(s, 1);
  const float* beta = ptr<const float>(s, 2);
  const float* film = ptr<const float>(s, 3);
  const float* add = ptr<const float>(s, 4);
  const int channels = val(s, 5), c0 = gc0 - c_base;
  const int gs = gamma != nullptr ? channels / val(d, D_NGROUPS) : 1;  // GroupNorm group size
  const int g_lo = c0 / gs;
  // What no earlier launch writes (the description, the parameters, this step's FiLM) is read before the wait
  // below, so that after it only the activations are left to fetch.
  for (int c = threadIdx.x; !(SKIP & 1) && c < k_slice; c += blockDim.x) {
    const int cc = c0 + c;
    const bool norm = cc < channels && gamma != nullptr, shift = cc < channels && film != nullptr;
    Ps[c] = norm ? __ldg(gamma + cc) : 0.f;
    Ps[k_slice + c] = norm ? __ldg(beta + cc) : 0.f;
    Ps[2 * k_slice + c] = shift ? __ldg(film + cc) : 0.f;
    Ps[3 * k_slice + c] = shift ? __ldg(film + channels + cc) : 0.f;
  }
  __syncthreads();
  // Launched with programmatic stream serialization, the next launch may start now (its weight copies overlap
  // this one's tail), and this one waits here for the previous launch's sums.
  pdl_launch_dependents();
  pdl_wait();

  // Global reads come in batches of independent loads per thread (one memory latency a batch, not one a load): at
  // batch 1 the prologue is latency-bound, and each round trip waits behind the other blocks' weight streams. The
  // input rows' loads (activations and residual) are issued first, then the statistics' (one batch each at the big
  // launches' shapes), so the prologue costs about one round trip after the wait; the padding rows are only zeroed.
  constexpr int UNROLL = 8, UNROLL_STATS = 16;
  float* save = ptr<float>(d, D_SAVE);
  const int n_in = t_in * k_slice;  // input rows 0 .. t_in - 1 (shared rows PADR ..)
  // Zero padding: PADR rows before the input and PADR after it, all that an output row below t_out reads (rows
  // further down feed only the product's rows at or past t_out, which are never stored).
  for (int i = threadIdx.x; !(SKIP & 1) && i < 2 * PADR * k_slice; i += blockDim.x) {
    const int r = i / k_slice;
    As[(r < PADR ? r : r + t_in) * ald + i % k_slice] = to_act(0.f, As);
  }
  // Every thread takes the first pass (it holds the statistics' barriers), whether or not it has input elements.
  for (int base = threadIdx.x; !(SKIP & 1) && (base == threadIdx.x || base < n_in); base += UNROLL * blockDim.x) {
    float v[UNROLL], ad[UNROLL];
#pragma unroll
    for (int u = 0; u < UNROLL; ++u) {
      const int i = base + u * blockDim.x, t = i / k_slice, cc = c0 + i % k_slice;
      const bool in = i < n_in && cc < channels;
      v[u] = in ? __ldg(x + t * channels + cc) : 0.f;
      ad[u] = in && add != nullptr ? __ldg(add + t * channels + cc) : 0.f;
    }
    if (base == threadIdx.x && gamma != nullptr) {  // GroupNorm statistics of every group the slice touches
      const int g_hi = min(c0 + k_slice, channels) - 1, n = t_in * gs;
      for (int g = g_lo; g <= g_hi / gs; ++g) {
        float sum = 0.f, sq = 0.f;
        for (int b = threadIdx.x; b < n; b += UNROLL_STATS * blockDim.x) {
          float w[UNROLL_STATS];
#pragma unroll
          for (int u = 0; u < UNROLL_STATS; ++u) {
            const int i = b + u * blockDim.x;
            w[u] = i < n ? __ldg(x + (i / gs) * channels + g * gs + i % gs) : 0.f;
          }
#pragma unroll
          for (int u = 0; u < UNROLL_STATS; ++u) sum += w[u], sq += w[u] * w[u];
        }
        for (int o = 16; o > 0; o >>= 1) {
          sum += __shfl_down_sync(0xffffffffu, sum, o);
          sq += __shfl_down_sync(0xffffffffu, sq, o);
        }
        if (threadIdx.x % 32 == 0) red[0][threadIdx.x / 32] = sum, red[1][threadIdx.x / 32] = sq;
        __syncthreads();
        if (threadIdx.x == 0) {
          float a = 0.f, b2 = 0.f;
          for (int i = 0; i < NW; ++i) a += red[0][i], b2 += red[1][i];
          const float mean = a / n;
          stats[0][g - g_lo] = mean;
          stats[1][g - g_lo] = rsqrtf(fmaxf(b2 / n - mean * mean, 0.f) + 1e-5f);
        }
        __syncthreads();
      }
    }
#pragma unroll
    for (int u = 0; u < UNROLL; ++u) {
      const int i = base + u * blockDim.x, t = i / k_slice, c = i % k_slice, cc = c0 + c;
      if (i >= n_in) break;
      float h = v[u];
      if (cc < channels) {
        if (gamma != nullptr)
          h = mish((h - stats[0][cc / gs - g_lo]) * stats[1][cc / gs - g_lo] * Ps[c] + Ps[k_slice + c]);
        if (film != nullptr) h = h * Ps[2 * k_slice + c] + Ps[3 * k_slice + c];
        h += ad[u];
        if (save != nullptr && blockIdx.x == 0) save[t * cin + gc0 + c] = h;
      }
      As[(PADR + t) * ald + c] = to_act(h, As);
    }
  }

  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int in_stride = val(d, D_IN_STRIDE);
  int offset[MAXK], phase[MAXK];
#pragma unroll
  for (int j = 0; j < MAXK; ++j) {
    const bool tap = j < k && !second;  // the second convolution's one tap: offset 0, phase 0
    offset[j] = tap ? val(d, D_OFFSETS + j) : 0, phase[j] = tap ? val(d, D_PHASES + j) : 0;
  }
  wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[2];  // bf16: phase 0 and 1
  float acc8[2][2][4] = {};  // int8: phase, 8-column half, mma.m16n8k16's accumulator registers
  wmma::fill_fragment(acc[0], 0.f);
  wmma::fill_fragment(acc[1], 0.f);
  for (int ch = 0; ch < chunks; ++ch) {
    cp_wait<STAGES - 2>();
    __syncthreads();  // this chunk's tile (and, at ch = 0, the input slice) visible; chunk ch - 1 done by all
    if (ch + STAGES - 1 < chunks) load_stage(ch + STAGES - 1, (ch + STAGES - 1) % STAGES);
    cp_commit();
    if constexpr (INT8) {  // each lane reads its own B fragments (8 bytes a tap) and widens them in registers
      const unsigned char* q = Qs + (ch % STAGES) * MAXK * 16 * NTILE + (warp * 32 + lane) * 8;
      const int a_row = lane % 16, a_col = 8 * (lane / 16);  // the lane's ldmatrix row
      unsigned a[MAXK][4];
      uint2 raw[MAXK];
#pragma unroll
      for (int j = 0; j < MAXK; ++j) {  // every tap's operands first, so that their shared loads overlap
        if (j < k && !(SKIP & 2)) {
          ldmatrix_x4(a[j], As + (PADR + offset[j] + in_stride * a_row) * ald + ch * 16 + a_col);
          raw[j] = *reinterpret_cast<const uint2*>(q + j * NW * 256);
        }
      }
#pragma unroll
      for (int j = 0; j < MAXK; ++j) {
        if (j < k && !(SKIP & 2)) {
          unsigned b[4];
          widen_biased(raw[j].x, b[0], b[1]);
          widen_biased(raw[j].y, b[2], b[3]);
          if (phase[j]) {  // (a branch: a runtime index into acc8 would put it in local memory)
            mma_16816(acc8[1][0], a[j], b[0], b[1]);
            mma_16816(acc8[1][1], a[j], b[2], b[3]);
          } else {
            mma_16816(acc8[0][0], a[j], b[0], b[1]);
            mma_16816(acc8[0][1], a[j], b[2], b[3]);
          }
        }
      }
    } else {
      const __nv_bfloat16* tile = Bs + (ch % STAGES) * MAXK * 16 * BLD + warp * 16;
#pragma unroll
      for (int j = 0; j < MAXK; ++j) {
        if (j >= k || (SKIP & 2)) break;
        wmma::fragment<wmma::matrix_a, 16, 16, 16, __nv_bfloat16, wmma::row_major> a;
        wmma::fragment<wmma::matrix_b, 16, 16, 16, __nv_bfloat16, wmma::row_major> b;
        load_shared(a, As + (PADR + offset[j]) * ald + ch * 16, in_stride * ald, true);
        load_shared(b, tile + j * 16 * BLD, BLD, false);
        if (phase[j])
          wmma::mma_sync(acc[1], a, b, acc[1]);
        else
          wmma::mma_sync(acc[0], a, b, acc[0]);
      }
    }
  }

  cp_wait<0>();
  __syncthreads();  // every warp is done with the tiles: their space holds the partial sums now
  float* part = reinterpret_cast<float*>(Bs) + warp * 512;  // per phase, a row-major 16 x 16 tile
  const int n_phases = second ? 1 : val(d, D_NPHASES), out_stride = second ? 1 : val(d, D_OUT_STRIDE);
  if constexpr (INT8) {
    const int g = lane / 4, c = 2 * (lane % 4);
#pragma unroll
    for (int p = 0; p < 2; ++p)
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        float* tile = part + p * 256 + h * 8 + c;
        tile[g * 16] = acc8[p][h][0], tile[g * 16 + 1] = acc8[p][h][1];
        tile[(g + 8) * 16] = acc8[p][h][2], tile[(g + 8) * 16 + 1] = acc8[p][h][3];
      }
  } else {
    wmma::store_matrix_sync(part, acc[0], 16, wmma::mem_row_major);
    wmma::store_matrix_sync(part + 256, acc[1], 16, wmma::mem_row_major);
  }
  __syncwarp();
  float* out = ptr<float>(d, second ? D_OUT2 : D_OUT);
  const float* bias = ptr<const float>(d, second ? D_BIAS2 : D_BIAS);
  const float* scale = ptr<const float>(d, second ? D_SCALE2 : D_SCALE);
  for (int i = lane; i < n_phases * 256; i += 32) {
    const int p = i / 256, m = (i % 256) / 16, col = n0 + warp * 16 + i % 16, row = out_stride * m + p;
    if (!(SKIP & 4) && row < t_out && col < cout)
      atomicAdd(out + row * cout + col, part[i] * (INT8 ? scale[col] : 1.f) + (blockIdx.y == 0 ? bias[col] : 0.f));
  }
}

extern "C" __global__ void __launch_bounds__(256, MIN_BLOCKS) conv_w8(const long long* desc) {
  conv_body<8, false>(desc);
}
extern "C" __global__ void __launch_bounds__(32) conv_w1(const long long* desc) { conv_body<1, false>(desc); }
extern "C" __global__ void __launch_bounds__(256, MIN_BLOCKS) conv_w8_int8(const long long* desc) {
  conv_body<8, true>(desc);
}
extern "C" __global__ void __launch_bounds__(32) conv_w1_int8(const long long* desc) { conv_body<1, true>(desc); }


// Zeroes the activation arena before a step (n4 float4s), after the previous step's last launch.
extern "C" __global__ void zero_arena(float4* arena, long long n4) {
  pdl_launch_dependents();
  pdl_wait();
  for (long long i = blockIdx.x * blockDim.x + threadIdx.x; i < n4; i += static_cast<long long>(gridDim.x) * blockDim.x)
    arena[i] = make_float4(0.f, 0.f, 0.f, 0.f);
}

// One DDIM step (eta = 0) on the sample, after the step's last launch: with coef = (1 / sqrt(abar_t),
// sqrt(1 - abar_t), sqrt(abar_prev), sqrt(1 - abar_prev), clip), x0 = (x - coef1 eps) coef0, clipped to [-1, 1]
// when clip != 0, then x = coef2 x0 + coef3 eps (diffusion.ddim_step). n: elements of x and eps.
extern "C" __global__ void ddim_update(const float* eps, float* x, const float* coef, long long n) {
  pdl_launch_dependents();
  pdl_wait();
  const long long i = blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= n) return;
  float x0 = (x[i] - coef[1] * eps[i]) * coef[0];
  if (coef[4] != 0.f) x0 = fminf(fmaxf(x0, -1.f), 1.f);
  x[i] = coef[2] * x0 + coef[3] * eps[i];
}

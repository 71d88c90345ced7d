# Sourced by the device scripts: the XLA flag sets they time, by name (XLA_FLAGSETS[name] -> XLA_FLAGS).
# CMDBUF: command buffers (CUDA graphs) for every thunk type the training and sampler loops contain.
CMDBUF=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL
declare -A XLA_FLAGSETS=(
  [default]=""
  [cublas]="--xla_gpu_enable_triton_gemm=false"
  [cmdbuf]="$CMDBUF"
  # The same graphs with their kernels ordered by data dependencies only (XLA derives the edges from buffer use
  # conflicts), so independent ones may run side by side. The default mode (LHS in XLA's current source) keeps the
  # schedule's serial order. Session 49 timed both on the keypoint step: no gain (NOTES.md).
  [cmdbuf_concurrent]="$CMDBUF --xla_gpu_command_buffer_scheduling_mode=CONCURRENT"
  [cmdbuf_regions]="$CMDBUF --xla_gpu_command_buffer_scheduling_mode=CONCURRENT_REGIONS --xla_gpu_graph_enable_concurrent_region=true"
)

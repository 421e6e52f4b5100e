# Sourced by the bench scripts: ISA=avx512|avx2|sse|generic caps both sides' vector code.
#   act-rs: ACT_RS_MAX_ISA; PyTorch: ATEN_CPU_CAPABILITY (ATen's kernels), ONEDNN_MAX_CPU_ISA
#   (oneDNN's convolutions) and MKL_ENABLE_INSTRUCTIONS (MKL's SGEMM, which runs PyTorch's linear
#   layers and matmuls on x86: without it they stay at AVX-512 under the other two caps).
#   Unset: each side uses all this CPU has.
isa=${ISA:-}
pt_env=()
case "$isa" in
  "") ;;
  avx512) pt_env=(ATEN_CPU_CAPABILITY=avx512 ONEDNN_MAX_CPU_ISA=AVX512_CORE MKL_ENABLE_INSTRUCTIONS=AVX512) ;;
  avx2) pt_env=(ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2) ;;
  sse|generic) pt_env=(ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=SSE41 MKL_ENABLE_INSTRUCTIONS=SSE4_2) ;;
  *) echo "ISA=$isa: expected avx512, avx2, sse or generic" >&2; exit 2 ;;
esac
if [ -n "$isa" ]; then export ACT_RS_MAX_ISA=$isa; fi

# Sourced by the bench scripts: ISA=avx512|avx2|sse|generic caps both sides' vector code.
#   act-rs: ACT_RS_MAX_ISA; PyTorch: ATEN_CPU_CAPABILITY (ATen's kernels) and ONEDNN_MAX_CPU_ISA
#   (oneDNN's convolutions and matmuls). Unset: each side uses all this CPU has.
isa=${ISA:-}
pt_env=()
case "$isa" in
  "") ;;
  avx512) pt_env=(ATEN_CPU_CAPABILITY=avx512 ONEDNN_MAX_CPU_ISA=AVX512_CORE) ;;
  avx2) pt_env=(ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2) ;;
  sse|generic) pt_env=(ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=SSE41) ;;
  *) echo "ISA=$isa: expected avx512, avx2, sse or generic" >&2; exit 2 ;;
esac
if [ -n "$isa" ]; then export ACT_RS_MAX_ISA=$isa; fi

#!/usr/bin/env bash
# The model bench's GPU step (issue 5): Burn's wgpu backend (Vulkan) on a GPU against PyTorch
# on the same GPU, the same network and run as `make bench`'s CPU one
# (crates/train/benches/model.rs).
#
#   bench/gpu.sh build   here, on a machine with the crates: builds the bench with
#                        `--features wgpu` (not built by CI: it rebuilds most of Burn), copies
#                        it, stripped and xz-compressed, to .gpu/model-bench.xz (~10 MB: the
#                        stripped binary, ~60 MB, would not fit the 64 MiB a device call
#                        carries) and fetches the Vulkan loader's packages into .gpu/ (.gpu
#                        is ignored by git)
#   bench/gpu.sh run     on the GPU machine, from the checkout's root, with .gpu carried:
#                        writes target/bench/model.{json,md} and copies them, the log and
#                        nvidia-smi's report to $OUT (default target/bench/gpu)
#
# The GPU machine reaches no registry, so the binary is built here. Not `--features cuda`:
# Burn 0.22.1's CUDA backend (cubecl-cuda 0.11) builds against an LLVM that its build script
# downloads from GitHub, which this workplace cannot reach.
set -uo pipefail
cd "$(dirname "$0")/.."

case "${1:-}" in
build)
    set -e
    exe=$(cargo bench -p deepfly-train --bench model --features wgpu --no-run --locked \
        --message-format=json |
        python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "model":
        print(m["executable"])')
    [ -n "$exe" ] || { echo "gpu.sh: cargo named no bench executable" >&2; exit 1; }
    mkdir -p .gpu
    rm -f .gpu/model-bench .gpu/model-bench.xz
    cp "$exe" .gpu/model-bench
    strip .gpu/model-bench
    xz -T0 -6 .gpu/model-bench
    grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >>.git/info/exclude
    # The Vulkan loader and the GL vendor-neutral libraries that NVIDIA's Vulkan driver
    # links (the set the device machine's notes name), in case its image lacks them. amd64
    # whatever this machine is: the GPU machine is x86-64.
    lists=$(mktemp -d)
    mkdir -p "$lists/partial"
    o="-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=$lists"
    apt-get $o update >/dev/null
    (cd .gpu && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
    rm -rf "$lists"
    ls -l .gpu
    ;;
run)
    out=${OUT:-target/bench/gpu}
    mkdir -p "$out"
    [ -f .gpu/model-bench.xz ] || { echo "gpu.sh: no .gpu/model-bench.xz (run 'bench/gpu.sh build' and carry .gpu)" >&2; exit 1; }
    bin=$(mktemp -d)/model-bench
    if command -v xz >/dev/null; then
        xz -dc .gpu/model-bench.xz >"$bin"
    else
        python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' .gpu/model-bench.xz "$bin"
    fi
    chmod +x "$bin"
    nvidia-smi >"$out/nvidia-smi.txt" 2>&1
    log="$out/model-gpu.log"
    : >"$log"
    if ! ldconfig -p | grep -q 'libvulkan\.so\.1' || ! ldconfig -p | grep -q 'libGLdispatch\.so\.0'; then
        for f in .gpu/*.deb; do [ -f "$f" ] && dpkg -x "$f" /; done
        ldconfig
        echo "Vulkan loader and GL libraries unpacked from .gpu" >>"$log"
    fi
    icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$icd" ]; then
        export VK_DRIVER_FILES=$icd
    fi
    echo "VK_DRIVER_FILES=${VK_DRIVER_FILES:-}" >>"$log"
    BENCH_DEVICE=${BENCH_DEVICE:-wgpu:0} BENCH_TORCH_DEVICE=${BENCH_TORCH_DEVICE:-cuda} \
        BENCH_ROUNDS=${BENCH_ROUNDS:-3} BENCH_FORWARDS=${BENCH_FORWARDS:-20} \
        BENCH_STEPS=${BENCH_STEPS:-10} timeout "${GPU_BENCH_TIMEOUT:-420}" \
        "$bin" --bench 2>&1 | tee -a "$log"
    rc=${PIPESTATUS[0]}
    for f in model.json model.md; do
        if [ -f "target/bench/$f" ]; then cp "target/bench/$f" "$out/gpu-$f"; fi
    done
    exit "$rc"
    ;;
*)
    echo "usage: bench/gpu.sh build|run" >&2
    exit 2
    ;;
esac

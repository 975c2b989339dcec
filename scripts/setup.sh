#!/usr/bin/env bash
# Set up hcexport on a fresh machine, in .venv beside this script's repository.
#
#   bash scripts/setup.sh         the package and what it needs to compile, verify and explain
#   bash scripts/setup.sh --dev   also the test tools, Ray (hcexport sweep), scikit-learn (hcexport distill), and clang for the compiler matrix
#
# torch is installed first, pinned, as a CPU build: `pip install torch==2.13.0` takes the CPU
# wheel where one is provided locally (as on the hcexport CI machines). Elsewhere, point
# TORCH_INDEX_URL at PyTorch's CPU wheel index so pip never pulls a multi-GB CUDA build.
# Because torch is already present, hcexport's own `torch>=2.6` requirement installs nothing.
set -euo pipefail
cd "$(dirname "$0")/.."

dev=0
[ "${1:-}" = "--dev" ] && dev=1
python=${PYTHON:-python3}

[ -x .venv/bin/python ] || "$python" -m venv .venv
pip=(.venv/bin/python -m pip --disable-pip-version-check -q)
"${pip[@]}" install --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  "${pip[@]}" install "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
fi
if [ "$dev" = 1 ]; then
  "${pip[@]}" install -e ".[dev,sweep,distill]"
else
  "${pip[@]}" install -e .
fi

need_apt=()
if [ "$dev" = 1 ]; then
  command -v gcc >/dev/null || need_apt+=(gcc)
  command -v g++ >/dev/null || need_apt+=(g++)
  command -v clang >/dev/null || need_apt+=(clang)
  command -v chromium >/dev/null || need_apt+=(chromium)
  command -v arm-none-eabi-gcc >/dev/null || need_apt+=(gcc-arm-none-eabi)
  [ -e /usr/lib/arm-none-eabi/newlib/libm.a ] || need_apt+=(libnewlib-arm-none-eabi)
  command -v qemu-system-arm >/dev/null || need_apt+=(qemu-system-arm)
  # tests/test_build_matrix.py: AArch64 (user-mode qemu) and RISC-V rv32 (picolibc, qemu virt)
  command -v aarch64-linux-gnu-gcc >/dev/null || need_apt+=(gcc-aarch64-linux-gnu)
  command -v qemu-aarch64-static >/dev/null || need_apt+=(qemu-user-static)
  command -v riscv64-unknown-elf-gcc >/dev/null || need_apt+=(gcc-riscv64-unknown-elf)
  [ -e /usr/lib/picolibc/riscv64-unknown-elf/picolibc.specs ] || need_apt+=(picolibc-riscv64-unknown-elf)
  command -v qemu-system-riscv32 >/dev/null || need_apt+=(qemu-system-misc)
  # the firmware boards sifive-e, riscv32-virt (the tools above) and aarch64-virt (qemu-system-aarch64)
  command -v qemu-system-aarch64 >/dev/null || need_apt+=(qemu-system-arm)
  # tests/test_packages.py: the artifact's CMake target, built as a firmware team's CMake project would
  command -v cmake >/dev/null || need_apt+=(cmake)
  # tests/test_firmware.py: the firmware project's Makefile
  command -v make >/dev/null || need_apt+=(make)
fi
if [ "${#need_apt[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "setup: please install ${need_apt[*]} (needed by the tests)" >&2
  fi
fi
echo "setup: ready ($(.venv/bin/python -c 'import torch, hcexport; print("hcexport", hcexport.__version__, "torch", torch.__version__)'))"

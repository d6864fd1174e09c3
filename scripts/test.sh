#!/usr/bin/env bash
# Installs the system packages the tests need (only when missing), then runs every test in the
# workspace. Extra arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."

packages=(
  libvolpack1-dev     # brainsmall.den, the real MRI the tests render
  fonts-dejavu-core   # labels in the plots of eval reproject
  xvfb                # the window test's X server
  mesa-vulkan-drivers # lavapipe: the wgpu adapter without a GPU
  libvulkan1
  libopenxr-loader1   # the Khronos OpenXR loader; the OpenXR test loads a scripted runtime through it
  openxr-layer-corevalidation  # XR_APILAYER_LUNARG_core_validation, for the validation test
  vulkan-validationlayers      # VK_LAYER_KHRONOS_validation, for the validation tests
  libxkbcommon-x11-0 libxcursor1 libxrandr2 libxi6  # what winit opens on X11
  iproute2            # ip: multicast on loopback for the mDNS tests
  libopenmpi-dev openmpi-bin  # Open MPI, for the sort-last test under mpirun (app/tests/mpi.rs)
  libclang-dev        # bindgen, for the mpi crate's bindings
)
. scripts/lib/apt.sh
apt_install_missing scripts/test.sh "${packages[@]}"

# The discovery tests (app/tests/resources.rs) run real mDNS on this machine. Loopback carries
# no multicast unless told to; a machine with another multicast interface would do as well.
if ! ip link show lo | grep -q MULTICAST; then
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo ip link set lo multicast on || echo "scripts/test.sh: could not turn on multicast on lo; the mDNS tests need it"
fi

# Real DICOM samples for the loader tests (tests/tests/dicom.rs): pydicom's and pydicom-data's
# test files, from their PyPI wheels, unpacked once into a cache.
export VOXWARP_DICOM_DATA="${VOXWARP_DICOM_DATA:-$HOME/.cache/voxwarp/dicom}"
if [ ! -f "$VOXWARP_DICOM_DATA/.fetched" ]; then
  python3 -m pip --version >/dev/null 2>&1 || apt_install_missing scripts/test.sh python3-pip
  mkdir -p "$VOXWARP_DICOM_DATA/wheels"
  python3 -m pip download --quiet --no-deps -d "$VOXWARP_DICOM_DATA/wheels" pydicom==3.0.2 pydicom-data==1.0.0
  for w in "$VOXWARP_DICOM_DATA"/wheels/*.whl; do python3 -m zipfile -e "$w" "$VOXWARP_DICOM_DATA"; done
  touch "$VOXWARP_DICOM_DATA/.fetched"
fi

# A private runtime folder quiets lavapipe's warning about a missing XDG_RUNTIME_DIR.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
# The OpenXR test's scripted runtime is a cdylib, which `cargo test` does not build on its own.
cargo build --release -p voxwarp-xr-test-runtime
# Sort-last over MPI is a feature (a plain build needs no MPI). On in this one build, its tests
# (app/tests/mpi.rs, under mpirun) run with the rest, and the app is built once: a second
# build with the feature took 6 of CI's 30 minutes.
cargo test --workspace --release --features app/mpi "$@"

# render-backend's own unit tests (its lib has `test = false`): in the dev profile, because a
# release test harness compiles the SIMD kernel a second time (~11 CPU-minutes on a slow hour
# here, 22 before the gradient loop in `Scene::shade`); dev deps and harness take ~2 minutes from nothing, the tests
# ~10 s.
cargo test -p render-backend --lib "$@"

# The fuzz targets' corpora are replayed above, by tests/tests/fuzz_replay.rs: it compiles the
# fuzz bodies inside the workspace (tests/fuzz is its own workspace, for cargo fuzz, and a
# separate build of it took 8 of CI's 34 minutes).

# The GPU tests once more under the Vulkan validation layer (app/tests/validation.rs covers the
# binary's GPU and OpenXR paths). The layer reports on stdout from C, past the test harness's
# capture: the run fails on any report, or if the layer never loaded. A fresh cache, or shader
# modules the layer checked in an earlier run would not be checked again. The same packages and
# features as the run above, so nothing is built again: `-p voxwarp-tests` alone resolves other
# features, and rebuilt render-backend and the tests (about 10 of CI's 36 minutes).
if (($# == 0)); then
  log="$(mktemp)"
  XDG_CACHE_HOME="$(mktemp -d)" VK_INSTANCE_LAYERS=VK_LAYER_KHRONOS_validation VK_LOADER_DEBUG=layer \
    cargo test --workspace --release --features app/mpi --test integration -- gpu_backend:: gpu_reprojector:: near_plane:: \
    >"$log" 2>&1 \
    || { cat "$log"; exit 1; }
  grep -q 'Inserted device layer "VK_LAYER_KHRONOS_validation"' "$log" || { echo "validation layer not loaded"; exit 1; }
  if grep "Validation Error" "$log"; then
    echo "scripts/test.sh: Vulkan validation errors in the GPU tests"; exit 1
  fi
  grep "test result" "$log"
fi

# Sourced by the GPU scripts that run robosuite (carry .gl .carry_rs): installs the libEGL / libglvnd debs the image
# lacks, points glvnd at NVIDIA's EGL, unzips robosuite into /tmp/rs once per machine, and exports the robosuite
# interpreter with EGL rendering. Run from the repository root.
for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig
V=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json; [ -f $V ] && export __EGL_VENDOR_LIBRARY_FILENAMES=$V
[ -d /tmp/rs/robosuite ] || { mkdir -p /tmp/rs && python3 -m zipfile -e .carry_rs/robosuite_py312.zip /tmp/rs; } \
  || { echo "robosuite_env.sh: cannot unzip .carry_rs/robosuite_py312.zip"; exit 1; }
export DP_JAX_ROBOSUITE_PYTHON=$PWD/.carry_rs/rspython MUJOCO_GL=egl

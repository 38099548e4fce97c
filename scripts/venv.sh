# Sourced by the other scripts: make_venv DIR -> a Python 3 virtual environment at DIR.
# On a fresh Debian, `python3 -m venv` needs the python3-venv package; install it if we can.
make_venv() {
  local dir=$1
  if [ -x "$dir/bin/python" ]; then return 0; fi
  if ! python3 -m venv "$dir" 2>/dev/null; then
    rm -rf "$dir"
    if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
      echo "installing python3-venv (Debian)" >&2
      apt-get update -qq && apt-get install -y -qq --no-install-recommends python3-venv >/dev/null
      python3 -m venv "$dir"
    else
      echo "error: python3 -m venv failed; install your distribution's python3-venv package" >&2
      return 1
    fi
  fi
  "$dir/bin/python" -m pip install -q --upgrade pip
}

# install_egl: the system libraries moderngl needs for headless EGL rendering (Mesa llvmpipe
# where there is no GPU). Without them fv falls back to its numpy rasterizer and says so.
install_egl() {
  local pkgs="libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
  if ! command -v dpkg >/dev/null || dpkg -s $pkgs >/dev/null 2>&1; then return 0; fi
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "installing EGL/Mesa libraries (Debian)" >&2
    apt-get update -qq && apt-get install -y -qq --no-install-recommends $pkgs >/dev/null
  else
    echo "warning: EGL libraries missing and not root: rendering will use the numpy fallback" >&2
  fi
}

# install_gltf_validator DIR: the Khronos glTF validator from npm into DIR/node_modules, where
# node and npm are installed (tests/runtime/test_gltf_validator.py is skipped without it).
install_gltf_validator() {
  local dir=$1
  if [ -d "$dir/node_modules/gltf-validator" ]; then return 0; fi
  if command -v node >/dev/null && command -v npm >/dev/null; then
    mkdir -p "$dir"
    npm install --silent --no-audit --no-fund --prefix "$dir" gltf-validator@2.0.0-dev.3.10 \
      || echo "warning: npm could not install gltf-validator: its test will be skipped" >&2
  else
    echo "note: no node/npm: the Khronos glTF validator's test will be skipped" >&2
  fi
}

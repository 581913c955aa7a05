# Sourced by the scripts (after `cd` to the project root): makes the project's virtual
# environment .venv/ (git-ignored) when it is missing and puts it first on PATH, so every
# python3 and pip the scripts and the tests run is the venv's. Nothing is ever installed into
# the system Python (Debian's and Ubuntu's refuse it: externally-managed-environment).
venv_dir="$PWD/.venv"
if [ ! -x "$venv_dir/bin/python3" ]; then
  if ! python3 -c 'import venv, ensurepip' 2>/dev/null; then
    # Debian splits venv's pip bootstrap into python3-venv.
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      echo "installing python3-venv with apt-get" >&2
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
    else
      echo "python3 cannot make a virtual environment: install python3-venv (sudo apt-get install python3-venv)" >&2
      exit 1
    fi
  fi
  python3 -m venv "$venv_dir"
fi
export VIRTUAL_ENV="$venv_dir"
export PATH="$venv_dir/bin:$PATH"

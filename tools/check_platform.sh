#!/usr/bin/env bash
# One-line, actionable errors before set-up starts: the ROS 2 Jazzy wheels exist only for
# CPython 3.10-3.13 on x86_64 Linux, and the interface package needs a C/C++ compiler.
set -u
py=${1:-python3}
if ! command -v "$py" >/dev/null 2>&1; then
  echo "error: '$py' not found; install CPython 3.10-3.13 or run 'make PYTHON=/path/to/python3.11'" >&2
  exit 1
fi
if [ "$(uname -s)" != "Linux" ] || [ "$(uname -m)" != "x86_64" ]; then
  echo "error: ROS 2 Jazzy wheels exist for x86_64 Linux only; this is $(uname -s) $(uname -m)" >&2
  exit 1
fi
ver=$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null)
case "$ver" in
  3.10|3.11|3.12|3.13) ;;
  *) echo "error: $py is Python ${ver:-unknown}; the Jazzy wheels need CPython 3.10-3.13 (make PYTHON=...)" >&2
     exit 1 ;;
esac
if ! "$py" -c 'import venv, ensurepip' >/dev/null 2>&1; then
  echo "error: $py lacks venv/ensurepip; on Debian: apt-get install python${ver}-venv" >&2
  exit 1
fi
for tool in cc c++; do
  if ! command -v "$tool" >/dev/null 2>&1; then
    echo "error: no C/C++ compiler ('$tool'); on Debian: apt-get install build-essential" >&2
    exit 1
  fi
done
if ! "$py" -c 'import sysconfig, os, sys; sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) else 1)'; then
  echo "error: Python headers missing for $py; on Debian: apt-get install python${ver}-dev" >&2
  exit 1
fi
exit 0

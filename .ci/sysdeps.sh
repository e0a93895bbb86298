#!/usr/bin/env bash
# System libraries avstim needs: libLLVM >= 17 (Dr.Jit's fast CPU backend; Debian 12's default
# LLVM 15 aborts it) and libGL (pymeshlab loads it).  Installs them with apt when missing and
# running as root; otherwise says exactly what to install.  Never fails the build for LLVM:
# without it avstim falls back to the slow scalar variant and says so.
set -u
missing=()
have_llvm=0
for f in /usr/lib/*-linux-gnu/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so*; do
  [ -e "$f" ] || continue
  v=$(basename "$f" | sed -nE 's/libLLVM(-|\.so\.)([0-9]+).*/\2/p')
  [ -n "$v" ] && [ "$v" -ge 17 ] && have_llvm=1
done
[ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "${DRJIT_LIBLLVM_PATH}" ] && have_llvm=1
[ "$have_llvm" = 1 ] || missing+=(libllvm19)
ldconfig -p 2>/dev/null | grep -q 'libGL.so.1' || missing+=(libgl1)
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "sysdeps: installing ${missing[*]} with apt-get"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
    || { echo "sysdeps: apt-get install ${missing[*]} failed; install them by hand" >&2; exit 1; }
else
  echo "sysdeps: missing system packages: ${missing[*]}" >&2
  echo "sysdeps: run as root: apt-get install -y ${missing[*]}   (libllvm19 gives the fast llvm_ad_* variant;" >&2
  echo "sysdeps: without it rendering uses the slow scalar variant; libgl1 is needed by pymeshlab)" >&2
  [[ " ${missing[*]} " == *" libgl1 "* ]] && exit 1
fi
exit 0

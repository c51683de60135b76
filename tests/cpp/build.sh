#!/usr/bin/env bash
# Builds the OpenIGTLink interop peer (igtl_peer.cxx) against the reference C++ library.
#
#   bash tests/cpp/build.sh OUTDIR      -> OUTDIR/igtl_peer
#
# Finds the library through pkg-config (openigtlink / OpenIGTLink) when it has a .pc file,
# else through the CMake package file Debian's libopenigtlink-dev installs
# (/usr/lib/openigtlink/OpenIGTLinkConfig.cmake: headers in /usr/include/openigtlink,
# libOpenIGTLink.so in /usr/lib). Exits 3 with a message naming what is missing when the
# compiler or the library is not there (`bash .ci/install-openigtlink` installs both), 1 when
# the compilation itself fails.
set -euo pipefail

if [ "$#" -ne 1 ]; then
  echo "usage: $0 OUTDIR" >&2
  exit 2
fi
out="$1"
here="$(cd "$(dirname "$0")" && pwd)"
cxx="${CXX:-g++}"

if ! command -v "$cxx" >/dev/null 2>&1; then
  echo "build.sh: no C++ compiler ($cxx) found; install g++ (bash .ci/install-openigtlink)" >&2
  exit 3
fi

cflags=""
libs=""
for pc in openigtlink OpenIGTLink; do
  if command -v pkg-config >/dev/null 2>&1 && pkg-config --exists "$pc" 2>/dev/null; then
    cflags="$(pkg-config --cflags "$pc")"
    libs="$(pkg-config --libs "$pc")"
    break
  fi
done

if [ -z "$libs" ]; then
  incdir=""
  libdir=""
  for cfg in /usr/lib/openigtlink/OpenIGTLinkConfig.cmake \
             /usr/lib/*/openigtlink/OpenIGTLinkConfig.cmake \
             /usr/local/lib/openigtlink/OpenIGTLinkConfig.cmake \
             /usr/local/lib/cmake/OpenIGTLink/OpenIGTLinkConfig.cmake; do
    [ -f "$cfg" ] || continue
    incdir="$(sed -n 's/^SET(OpenIGTLink_INCLUDE_DIRS "\([^" ]*\).*/\1/p' "$cfg" | head -n 1)"
    libdir="$(sed -n 's/^SET(OpenIGTLink_LIBRARY_DIRS "\([^" ]*\).*/\1/p' "$cfg" | head -n 1)"
    break
  done
  for d in "$incdir" /usr/include/openigtlink /usr/local/include/openigtlink; do
    if [ -n "$d" ] && [ -f "$d/igtlMessageBase.h" ]; then
      incdir="$d"
      break
    fi
  done
  if [ -z "$incdir" ] || [ ! -f "$incdir/igtlMessageBase.h" ]; then
    echo "build.sh: OpenIGTLink headers (igtlMessageBase.h) not found; install libopenigtlink-dev" \
         "(bash .ci/install-openigtlink)" >&2
    exit 3
  fi
  found=""
  for d in "$libdir" /usr/lib /usr/lib/x86_64-linux-gnu /usr/lib/aarch64-linux-gnu /usr/local/lib; do
    if [ -n "$d" ] && ls "$d"/libOpenIGTLink.so* >/dev/null 2>&1; then
      found="$d"
      break
    fi
  done
  if [ -z "$found" ]; then
    echo "build.sh: libOpenIGTLink.so not found; install libopenigtlink-dev" \
         "(bash .ci/install-openigtlink)" >&2
    exit 3
  fi
  cflags="-I$incdir"
  libs="-L$found -Wl,-rpath,$found -lOpenIGTLink -lpthread"
fi

mkdir -p "$out"
# shellcheck disable=SC2086  # cflags and libs are word lists
"$cxx" -std=c++11 -O1 -Wall -o "$out/igtl_peer" "$here/igtl_peer.cxx" $cflags $libs
echo "$out/igtl_peer"

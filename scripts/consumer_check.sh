#!/usr/bin/env bash
# Installs marionette into a temporary prefix and builds a separate consumer project against it,
# through find_package(marionette) and through pkg-config.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cmake -S . -B "$tmp/build" -G Ninja -DMARIONETTE_BUILD_TESTS=OFF -DMARIONETTE_BUILD_EXAMPLES=OFF \
      -DMARIONETTE_BUILD_BENCH=OFF -DMARIONETTE_BUILD_TOOLS=OFF -DCMAKE_INSTALL_PREFIX="$tmp/prefix" >/dev/null
cmake --install "$tmp/build" >/dev/null
cmake -S tests/consumer -B "$tmp/consumer" -G Ninja -DCMAKE_PREFIX_PATH="$tmp/prefix" >/dev/null
cmake --build "$tmp/consumer" >/dev/null
"$tmp/consumer/consumer"
PKG_CONFIG_PATH="$tmp/prefix/share/pkgconfig" g++ -O1 tests/consumer/main.cpp \
  $(PKG_CONFIG_PATH="$tmp/prefix/share/pkgconfig" pkg-config --cflags --libs marionette) -o "$tmp/consumer_pc"
"$tmp/consumer_pc"
echo "consumer_check: find_package and pkg-config consumers built and ran"

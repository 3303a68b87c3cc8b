#!/usr/bin/env bash
# tools/validate_gltf.sh FILE.gltf...: runs the Khronos glTF validator (npm package gltf-validator) on each
# file, external .bin buffers included, and prints every issue (errors, warnings, infos, hints).
# Exit status: 0 if no file has an error, 1 if some file has errors, 2 on a usage or setup problem.
#
# The validator is installed on first use into tools/.npm (git-ignored): `npm install gltf-validator`.
# It is a development tool only; neither the library, the tests nor CI need it.
# Set MARIONETTE_GLTF_VALIDATOR_DIR to use another folder that holds node_modules/gltf-validator.
set -euo pipefail

if [ "$#" -lt 1 ]; then
  echo "usage: $0 FILE.gltf [FILE.gltf...]" >&2
  exit 2
fi
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
dir="${MARIONETTE_GLTF_VALIDATOR_DIR:-$here/.npm}"
command -v node > /dev/null || { echo "$0: node is not installed (apt-get install nodejs npm)" >&2; exit 2; }
if [ ! -f "$dir/node_modules/gltf-validator/index.js" ]; then
  command -v npm > /dev/null || { echo "$0: npm is not installed (apt-get install npm)" >&2; exit 2; }
  echo "$0: installing gltf-validator into $dir" >&2
  mkdir -p "$dir"
  (cd "$dir" && npm install --no-audit --no-fund --silent gltf-validator > /dev/null) ||
    { echo "$0: npm install gltf-validator failed" >&2; exit 2; }
fi

NODE_PATH="$dir/node_modules" node - "$@" << 'EOF'
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');
const severities = ['error', 'warning', 'info', 'hint'];

async function check(file) {
  const full = path.resolve(file);
  let bytes;
  try {
    bytes = new Uint8Array(fs.readFileSync(full));
  } catch (e) {
    console.log(`${file}: cannot read (${e.message})`);
    return 1;
  }
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(full),
    maxIssues: 0,
    writeTimestamp: false,
    externalResourceFunction: (uri) => new Promise((resolve, reject) => {
      fs.readFile(path.resolve(path.dirname(full), decodeURIComponent(uri)), (err, data) => {
        if (err) reject(err.toString()); else resolve(new Uint8Array(data));
      });
    }),
  });
  const is = report.issues;
  console.log(`${file}: ${is.numErrors} errors, ${is.numWarnings} warnings, ${is.numInfos} infos, ${is.numHints} hints`);
  for (const m of is.messages)
    console.log(`  ${severities[m.severity] || m.severity} ${m.code} ${m.pointer || ''}: ${m.message}`);
  return is.numErrors > 0 ? 1 : 0;
}

(async () => {
  let status = 0;
  for (const f of process.argv.slice(2)) {
    try {
      status = Math.max(status, await check(f));
    } catch (e) {
      console.log(`${f}: the validator could not process it: ${e}`);
      status = 1;
    }
  }
  process.exit(status);
})();
EOF

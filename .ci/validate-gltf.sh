#!/usr/bin/env bash
# Validates GLB/glTF files with the Khronos glTF validator (npm package gltf-validator).
#
# Usage: .ci/validate-gltf.sh FILE...
# Installs the validator into ./cache/node on first use (override with VIPS_NODE_CACHE), prints
# one summary line per file plus every error and warning, and exits non-zero when any file has
# an error (numErrors > 0), cannot be read, or when no files are given.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
NODE_DIR="${VIPS_NODE_CACHE:-$ROOT/cache/node}"
VALIDATOR_VERSION="2.0.0-dev.3.10"

if [ "$#" -eq 0 ]; then
  echo "usage: $0 FILE..." >&2
  exit 2
fi
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  echo "validate-gltf: node and npm are required" >&2
  exit 2
fi
if [ ! -f "$NODE_DIR/node_modules/gltf-validator/package.json" ]; then
  mkdir -p "$NODE_DIR"
  npm install --prefix "$NODE_DIR" --no-audit --no-fund --silent \
    "gltf-validator@$VALIDATOR_VERSION" >&2
fi

NODE_PATH="$NODE_DIR/node_modules" node - "$@" <<'JS'
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');

async function main(files) {
  let failed = 0;
  for (const file of files) {
    let bytes;
    try {
      bytes = new Uint8Array(fs.readFileSync(file));
    } catch (e) {
      console.log(`FAIL ${file}: cannot read (${e.message})`);
      failed++;
      continue;
    }
    let report;
    try {
      report = await validator.validateBytes(bytes, {
        uri: path.basename(file),
        maxIssues: 200,
        // Never fetch what an asset names: our files are self-contained GLBs.
        externalResourceFunction: (uri) => Promise.reject(`external resource ${uri} refused`),
      });
    } catch (e) {
      console.log(`FAIL ${file}: validator rejected it (${e})`);
      failed++;
      continue;
    }
    const is = report.issues;
    const info = report.info || {};
    const status = is.numErrors > 0 ? 'FAIL' : 'ok  ';
    console.log(
      `${status} ${file}: ${is.numErrors} errors, ${is.numWarnings} warnings, ` +
        `${is.numInfos} infos, ${is.numHints} hints; ` +
        `${info.animationCount ?? 0} animations, ${info.totalVertexCount ?? 0} vertices, ` +
        `${info.maxInfluences ?? 0} max influences`
    );
    for (const m of is.messages) {
      if (m.severity <= 1) {
        const kind = m.severity === 0 ? 'error' : 'warning';
        console.log(`    ${kind} ${m.code} at ${m.pointer ?? m.offset ?? '?'}: ${m.message}`);
      }
    }
    if (is.numErrors > 0) failed++;
  }
  console.log(`validate-gltf: ${files.length - failed}/${files.length} files without errors`);
  process.exit(failed > 0 ? 1 : 0);
}

main(process.argv.slice(2)).catch((e) => {
  console.error(`validate-gltf: ${e}`);
  process.exit(2);
});
JS

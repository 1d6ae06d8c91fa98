#!/usr/bin/env bash
# Re-vendor three.js into the twin page's static files (no CDN: the page works offline).
#
#   bash tools/vendor_three.sh [VERSION]      # default: the pinned version below
#
# Fetches the npm package with `npm pack three@VERSION` (the ordinary npm client, which checks
# the tarball against the registry's integrity, recorded in VERSION) and copies the ES modules the 3D twin
# imports (jaxrov/deploy/twin/static/twin3d.js) with three's LICENSE. Commit the result.
set -euo pipefail
VERSION="${1:-0.188.0}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DEST="$ROOT/jaxrov/deploy/twin/static/vendor/three"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
cd "$TMP"
npm pack "three@$VERSION" --silent >/dev/null
tar xzf "three-$VERSION.tgz"
P="$TMP/package"
rm -rf "$DEST"
mkdir -p "$DEST/addons/loaders" "$DEST/addons/controls" "$DEST/addons/utils"
cp "$P/LICENSE" "$DEST/LICENSE"
cp "$P/build/three.module.js" "$P/build/three.core.js" "$DEST/"
for f in loaders/GLTFLoader.js loaders/PLYLoader.js loaders/OBJLoader.js \
         controls/OrbitControls.js utils/BufferGeometryUtils.js utils/SkeletonUtils.js; do
  cp "$P/examples/jsm/$f" "$DEST/addons/$f"
done
INTEGRITY="$(npm view "three@$VERSION" dist.integrity)"
cat > "$DEST/VERSION" <<EOT
three.js, npm package "three" version $VERSION (MIT, see LICENSE)
npm integrity: $INTEGRITY
files: build/three.module.js, build/three.core.js, and from examples/jsm/:
  loaders/GLTFLoader.js, loaders/PLYLoader.js, loaders/OBJLoader.js,
  controls/OrbitControls.js, utils/BufferGeometryUtils.js, utils/SkeletonUtils.js
unmodified; the page maps the bare specifier "three" to three.module.js with an import map.
re-vendor: bash tools/vendor_three.sh [VERSION]
EOT
echo "vendored three@$VERSION into $DEST"

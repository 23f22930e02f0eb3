#!/usr/bin/env bash
# wheels/: the companion wheel and every dependency's, for the Dockerfile's offline install.
#   tools/wheelhouse.sh [DIR]         (default DIR: wheels; PYTHON=... picks the interpreter)
# The interpreter must be the image's Python (3.11), whose wheels it needs.  This reaches the
# package index once (pip's cache makes a second run offline); the image build then needs no
# network at all.  DIR/SHA256SUMS lists the wheels: the image build copies it first, so a
# changed wheel invalidates the build cache (a bind mount's content does not, for buildah), and
# checks the wheels against it.
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-wheels}
python=${PYTHON:-python3}
want=3.11
have=$("$python" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
if [ "$have" != "$want" ]; then
    echo "wheelhouse.sh: $python is Python $have; the image runs $want" >&2
    exit 2
fi
rm -rf "$dir"
mkdir -p "$dir"
# Same sources, same wheel bytes (zip timestamps), so an unchanged tree reuses the image cache.
export SOURCE_DATE_EPOCH=${SOURCE_DATE_EPOCH:-$(git log -1 --format=%ct 2>/dev/null || echo 315532800)}
log=$(mktemp)
if ! "$python" -m pip wheel --quiet --disable-pip-version-check --wheel-dir "$dir" . > "$log" 2>&1; then
    cat "$log" >&2
    rm -f "$log"
    exit 1
fi
rm -f "$log"
(cd "$dir" && sha256sum -- *.whl > SHA256SUMS)
echo "wheelhouse.sh: $(wc -l < "$dir/SHA256SUMS") wheels in $dir"

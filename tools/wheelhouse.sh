#!/usr/bin/env bash
# wheels/: the companion wheel and every dependency's, for the Dockerfile's offline install.
#   tools/wheelhouse.sh [DIR]         (default DIR: wheels; PYTHON=... picks the interpreter)
# The interpreter must be the image's Python (3.11), whose wheels it needs.  This reaches the
# package index once (pip's cache makes a second run offline); the image build then needs no
# network at all.  DIR/SHA256SUMS lists the wheels: the image build copies it first, so a
# changed wheel invalidates the build cache (a bind mount's content does not, for buildah), and
# checks the wheels against it.
set -euo pipefail
dir=$(realpath -m "${1:-$(dirname "$0")/../wheels}")
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
want=3.11
have=$("$python" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
if [ "$have" != "$want" ]; then
    echo "wheelhouse.sh: $python is Python $have; the image runs $want" >&2
    exit 2
fi
mkdir -p "$dir"
rm -f "$dir"/*.whl "$dir"/SHA256SUMS   # only what this script puts there
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
if ! "$python" -m pip --version >/dev/null 2>&1; then
    # An interpreter without pip (Debian's python3): a throwaway venv has one.
    "$python" -m venv "$tmp/venv"
    python=$tmp/venv/bin/python
fi
# Same sources, same wheel bytes (fixed zip timestamps: 1980-01-01, the earliest zip allows),
# so an unchanged package reuses the image's build cache.
export SOURCE_DATE_EPOCH=${SOURCE_DATE_EPOCH:-315532800}
if ! "$python" -m pip wheel --quiet --disable-pip-version-check --wheel-dir "$dir" . > "$tmp/pip.log" 2>&1; then
    cat "$tmp/pip.log" >&2
    exit 1
fi
(cd "$dir" && sha256sum -- *.whl > SHA256SUMS)
echo "wheelhouse.sh: $(wc -l < "$dir/SHA256SUMS") wheels in $dir"

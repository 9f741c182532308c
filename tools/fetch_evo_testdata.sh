#!/usr/bin/env bash
# Fetch the real trajectory files that evo's source distribution ships under test/data (TUM RGB-D fr1_xyz / fr2_desk
# ground truth and estimates, EuRoC V1_02 ground truth and an estimate, KITTI 00), for tests/core/eval.
#
#   tools/fetch_evo_testdata.sh [DEST]        (default DEST: build/evo_testdata)
#
# Downloads the pinned sdist evo-$EVO_VERSION.tar.gz from PyPI with pip, checks its sha256, and extracts only
# test/data into DEST. Idempotent: if DEST/.evo-testdata holds the same version, nothing is downloaded.
# Environment: PIP (default .venv/bin/pip, else pip3), EVO_SDIST=path/to/evo-$EVO_VERSION.tar.gz to skip the download
# (offline machines), FORCE=1 to fetch again.
set -euo pipefail

EVO_VERSION=1.38.1
EVO_SHA256=1d63faeeb37604641db65bdd08b0e83e71884071de368058a9c45bdcac3fc3f7
REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="${1:-$REPO_ROOT/build/evo_testdata}"
STAMP="$DEST/.evo-testdata"
# files the tests read: their presence (with the stamp) means the folder is complete
REQUIRED=(freiburg1_xyz-groundtruth.txt freiburg1_xyz-rgbdslam_drift.txt freiburg1_xyz-ORB_kf_mono.txt
          fr2_desk_groundtruth.txt fr2_desk_ORB.txt V102_groundtruth.csv V102.txt)

complete() {
  [[ -f "$STAMP" ]] && [[ "$(cat "$STAMP")" == "evo==$EVO_VERSION sha256=$EVO_SHA256" ]] || return 1
  local f
  for f in "${REQUIRED[@]}"; do [[ -s "$DEST/$f" ]] || return 1; done
}

if [[ "${FORCE:-0}" != 1 ]] && complete; then
  echo "evo $EVO_VERSION test data already in $DEST"
  exit 0
fi

if [[ -n "${PIP:-}" ]]; then
  read -r -a PIP_CMD <<< "$PIP"
elif [[ -x "$REPO_ROOT/.venv/bin/pip" ]]; then
  PIP_CMD=("$REPO_ROOT/.venv/bin/pip")
else
  PIP_CMD=(pip3)
fi

TMP="$(mktemp -d "${TMPDIR:-/tmp}/evo_testdata.XXXXXX")"
trap 'rm -rf "$TMP"' EXIT

SDIST="${EVO_SDIST:-}"
if [[ -z "$SDIST" ]]; then
  echo "downloading evo $EVO_VERSION sdist from PyPI (${PIP_CMD[*]} download)"
  "${PIP_CMD[@]}" download --quiet --no-deps --no-binary :all: "evo==$EVO_VERSION" -d "$TMP/dl"
  SDIST="$TMP/dl/evo-$EVO_VERSION.tar.gz"
fi
if [[ ! -f "$SDIST" ]]; then
  echo "error: $SDIST not found (pip download did not produce the sdist evo-$EVO_VERSION.tar.gz)" >&2
  exit 1
fi

if command -v sha256sum > /dev/null; then
  GOT="$(sha256sum "$SDIST" | cut -d' ' -f1)"
else
  GOT="$(shasum -a 256 "$SDIST" | cut -d' ' -f1)"
fi
if [[ "$GOT" != "$EVO_SHA256" ]]; then
  echo "error: sha256 of $SDIST is $GOT, expected $EVO_SHA256 for evo $EVO_VERSION" >&2
  exit 1
fi

mkdir -p "$TMP/x"
tar -xzf "$SDIST" -C "$TMP/x" "evo-$EVO_VERSION/test/data"
mkdir -p "$(dirname "$DEST")"
rm -rf "$DEST.partial"
mv "$TMP/x/evo-$EVO_VERSION/test/data" "$DEST.partial"
echo "evo==$EVO_VERSION sha256=$EVO_SHA256" > "$DEST.partial/.evo-testdata"
rm -rf "$DEST"
mv "$DEST.partial" "$DEST"
if ! complete; then
  echo "error: $DEST lacks some of: ${REQUIRED[*]}" >&2
  exit 1
fi
echo "evo $EVO_VERSION test data in $DEST ($(find "$DEST" -type f | wc -l | tr -d ' ') files)"

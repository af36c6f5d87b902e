#!/usr/bin/env bash
# Checks the Python client clients/python (vla-attc-client): builds its sdist and, from the
# sdist, its wheel (python -m build; the build generates the gRPC stubs from proto/ with
# grpcio-tools), installs the wheel into a fresh virtual environment, and runs
# clients/python/tests with pytest against the real server binary (target/debug/vla-attc,
# which `cargo test` builds; the tests start and stop their own servers on 127.0.0.1).
#
#   scripts/python-client-check.sh
#   PYTHON=python3.13 scripts/python-client-check.sh     another interpreter (>= 3.10)
#   VLA_ATTC_BIN=target/release/vla-attc ...              another server binary
#   PYTEST_ARGS="-k session -x" ...                       passed on to pytest
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
start=$SECONDS

target="${CARGO_TARGET_DIR:-target}"
bin="${VLA_ATTC_BIN:-$target/debug/vla-attc}"
py="${PYTHON:-python3}"
# The build tool's venv is reused between runs; the venv the wheel goes into is always new.
tools="${TOOLS_VENV:-$target/python-client-build-venv}"
work="$(mktemp -d)"
cleanup() { rm -rf "$work"; }
trap cleanup EXIT
pip_q=(-q --disable-pip-version-check)

if [ ! -x "$bin" ]; then
  echo "no server binary at $bin: run \`cargo build --bin vla-attc\` (or cargo test) first, or set VLA_ATTC_BIN" >&2
  exit 1
fi
bin="$(cd "$(dirname "$bin")" && pwd)/$(basename "$bin")"
echo "== python-client-check: $("$py" --version 2>&1) ($(command -v "$py")), server $bin"

echo "== build tool venv ($tools): build + the build requirements of clients/python/pyproject.toml"
if [ ! -x "$tools/bin/python" ]; then
  "$py" -m venv "$tools"
fi
# [build-system] requires, so the build can run without a fresh isolated env each time
# (ISOLATED=1 builds the way pip does for users, downloading them into a throwaway env).
mapfile -t build_reqs < <("$tools/bin/python" - <<'PY'
import re
text = open("clients/python/pyproject.toml").read()
block = re.search(r"^\[build-system\](.*?)^\[", text, re.S | re.M).group(1)
print("\n".join(re.findall(r'"([^"]+)"', re.search(r"requires\s*=\s*\[(.*?)\]", block, re.S).group(1))))
PY
)
"$tools/bin/pip" install "${pip_q[@]}" --upgrade build "${build_reqs[@]}"
isolation=(--no-isolation)
if [ -n "${ISOLATED:-}" ]; then isolation=(); fi

echo "== python -m build clients/python (sdist, then the wheel from the sdist; ${isolation[*]:-isolated})"
"$tools/bin/python" -m build "${isolation[@]}" --outdir "$work/dist" clients/python >"$work/build.log" 2>&1 || {
  cat "$work/build.log"; echo "the build failed" >&2; exit 1; }
grep -E "generated gRPC stubs|Successfully built" "$work/build.log" || true
echo "(build: $((SECONDS - start)) s so far)"
sdist="$(ls "$work"/dist/*.tar.gz)"
wheel="$(ls "$work"/dist/*.whl)"
# The sdist carries the proto; the wheel the generated stubs (never committed).
tar -tzf "$sdist" >"$work/sdist.txt"
grep -q '/proto/vla_attc/v1/policy.proto$' "$work/sdist.txt" || { echo "the sdist lacks the proto" >&2; exit 1; }
echo "sdist $(basename "$sdist"): $(wc -l <"$work/sdist.txt") entries, the proto included"
"$tools/bin/python" - "$wheel" <<'PY'
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = {f"vla_attc_client/_pb/{n}" for n in ("policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py")} | {"vla_attc_client/py.typed"}
missing = need - names
assert not missing, f"the wheel lacks {sorted(missing)}"
print(f"wheel {sys.argv[1].rsplit('/', 1)[-1]}: {len(names)} files, stubs and py.typed included")
PY

echo "== fresh venv with the wheel and the test dependencies (pytest, safetensors, pillow)"
# Without a pip of its own (ensurepip is the slow part); the tool venv's pip installs into it.
"$py" -m venv --without-pip "$work/venv"
"$tools/bin/pip" --python "$work/venv/bin/python" install "${pip_q[@]}" --no-compile "$wheel[test]"
"$work/venv/bin/python" -c "import vla_attc_client, grpc, google.protobuf, numpy; print('installed', vla_attc_client.__version__, 'grpcio', grpc.__version__, 'protobuf', google.protobuf.__version__, 'numpy', numpy.__version__)"

echo "== pytest clients/python/tests against $bin"
# From outside the source tree, so the installed wheel is what gets imported.
cd "$work"
set +e
VLA_ATTC_BIN="$bin" "$work/venv/bin/python" -m pytest -p no:cacheprovider -q -rs \
  --rootdir "$repo/clients/python" "$repo/clients/python/tests" ${PYTEST_ARGS:-}
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi
echo "== python-client-check: pytest exit $rc, $((SECONDS - start)) s in all"
exit "$rc"

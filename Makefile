# The two README commands: `make run` and `make test`. Both call `make setup`, which alone
# creates or updates the virtual environment in .venv/.
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup run test test-fast test-portable bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile tools/mcap-ts/package-lock.json
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	# torch for training and for the test that an edge process imports none of numba, scipy, torch
	# while they are importable (installed first, so the project's own install keeps its pin).
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,ray]'
	# The benchmark reference, POGEMA 1.4.0, pins numpy<=1.26 and pydantic 1; it runs fine on
	# numpy 2 and pydantic.v1 (see services/experiments/pogema_ref.py), so it is installed without its pins.
	$(PY) -m pip install -q --no-deps pogema==1.4.0 gymnasium==0.28.1 jax-jumpy==1.0.0 farama-notifications cloudpickle
	# The PettingZoo API of services/envs: 1.24.3 is the last release that runs on that gymnasium 0.28.1.
	$(PY) -m pip install -q --no-deps pettingzoo==1.24.3
	# pogema-toolbox 0.1.1: only its map generators are used (cdc bench pogema); its pins (pydantic 1,
	# wandb, dask, ...) are for the parts we do not import, so it too goes without them.
	$(PY) -m pip install -q --no-deps pogema-toolbox==0.1.1 PyYAML
	# The PIBT reference of `cdc bench pibt`, pymapf 0.9.0 (its core needs nothing; extras not wanted).
	$(PY) -m pip install -q --no-deps pymapf==0.9.0
	$(PY) -c 'from pymapf.algorithms.pibt import pibt_step; from pymapf.algorithms.search import distance_table'
	# Headless Chromium for the dashboard browser test (Debian packages; skipped where apt is absent).
	command -v chromium >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null)
	# The PostgreSQL server for tests/test_api_postgres.py (a throwaway server per test run; skipped where apt is absent).
	command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null)
	# The Prometheus server for tests/test_prometheus.py (the test starts its own and stops it by PID; skipped where apt is absent).
	command -v prometheus >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq prometheus >/dev/null)
	# The official TypeScript MCAP reader (@mcap/core's McapIndexedReader, what Foxglove seeks with)
	# and Foxglove's published JSON Schemas, for the recording tests (tools/mcap-ts; Node.js >= 18).
	command -v npm >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm >/dev/null)
	cd tools/mcap-ts && npm ci --no-audit --no-fund --loglevel=error
	touch $(STAMP)

run: setup
	.venv/bin/cdc run --mode service --controller pibt --rch 0.5 --edge-processes 4

test: setup
	.venv/bin/lint-imports --no-logo  # the floors of DESIGN.md (pyproject.toml [tool.importlinter])
	$(PY) -m pytest

# The same suite without the tests marked `slow` (service-mode soaks, browser, real kills, PostgreSQL).
test-fast: setup
	.venv/bin/lint-imports --no-logo
	$(PY) -m pytest -m "not slow"

# The suite without `slow` tests under a second kernel dispatch, standing in for another CPU: torch's
# ATen kernels at their baseline (ATEN_CPU_CAPABILITY), torch's MKL at AVX2, NumPy's SIMD loops at
# x86-64-v2 only, OpenBLAS's GEMMs as on a Haswell (AVX2) machine; once on one thread, once on two.
# A test that compares floats exactly where the batch shape, thread count or kernels differ fails here.
PORTABLE := ATEN_CPU_CAPABILITY=default MKL_ENABLE_INSTRUCTIONS=AVX2 OPENBLAS_CORETYPE=Haswell \
	NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
test-portable: setup
	$(PORTABLE) OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m pytest -m "not slow"
	$(PORTABLE) OMP_NUM_THREADS=2 OPENBLAS_NUM_THREADS=2 MKL_NUM_THREADS=2 $(PY) -m pytest -m "not slow"

bench: setup
	.venv/bin/cdc bench sim

clean:
	rm -rf .venv runs

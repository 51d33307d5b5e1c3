# The two README commands: `make run` and `make test`. Both call `make setup`, which alone
# creates or updates the virtual environment in .venv/.
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup run test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	# The benchmark reference, POGEMA 1.4.0, pins numpy<=1.26 and pydantic 1; it runs fine on
	# numpy 2 and pydantic.v1 (see services/bench/pogema_ref.py), so it is installed without its pins.
	$(PY) -m pip install -q --no-deps pogema==1.4.0 gymnasium==0.28.1 jax-jumpy==1.0.0 farama-notifications cloudpickle
	# Headless Chromium for the dashboard browser test (Debian packages; skipped where apt is absent).
	command -v chromium >/dev/null 2>&1 || ! command -v apt-get >/dev/null 2>&1 || \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null)
	touch $(STAMP)

run: setup
	.venv/bin/cdc run --mode service --controller pibt --rch 0.5 --edge-processes 4

test: setup
	.venv/bin/lint-imports --no-logo  # the floors of DESIGN.md (pyproject.toml [tool.importlinter])
	$(PY) -m pytest

bench: setup
	.venv/bin/cdc bench sim

clean:
	rm -rf .venv runs

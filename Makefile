# The two commands of the README: `make demo` and `make test`. Both create .venv on first use (test: .venv-nuscenes too).
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-$(shell cksum pyproject.toml | cut -d' ' -f1)
# The nuScenes devkit in its own environment (it pins numpy < 2): tests/datasets and `export nuscenes --check`.
NUSCENES_VENV := .venv-nuscenes
NUSCENES_REQ := edge_omen/datasets/nuscenes/devkit-requirements.txt
NUSCENES_STAMP := $(NUSCENES_VENV)/.installed-$(shell cksum $(NUSCENES_REQ) | cut -d' ' -f1)

.PHONY: demo test test-slow bench clean nuscenes-env

$(STAMP): pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --disable-pip-version-check -e '.[test,onnxruntime]'
	@rm -f $(VENV)/.installed-* && touch $@

demo: $(STAMP)
	$(VENV)/bin/edge-omen demo

# tests/datasets compare against the nuScenes devkit, so the suite sets up its environment too.
# One worker per core; a module's tests stay in one worker, so its fixtures are built once.
test: $(STAMP) $(NUSCENES_STAMP)
	$(VENV)/bin/pytest -n auto --dist loadscope

test-slow: $(STAMP) $(NUSCENES_STAMP)
	$(VENV)/bin/pytest -m slow

nuscenes-env: $(NUSCENES_STAMP)

$(NUSCENES_STAMP): $(NUSCENES_REQ)
	@test -x $(NUSCENES_VENV)/bin/python || $(PYTHON) -m venv $(NUSCENES_VENV)
	$(NUSCENES_VENV)/bin/pip install --quiet --disable-pip-version-check -r $(NUSCENES_REQ)
	@rm -f $(NUSCENES_VENV)/.installed-* && touch $@

# every bench/ script, one after the other, into docs/performance.md (+ .json)
bench: $(STAMP)
	$(VENV)/bin/python bench/report.py

clean:
	rm -rf $(VENV) $(NUSCENES_VENV) demo-out .pytest_cache

PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench fuzz samples client-check clean

# the install compiles usdlattice's bytecode, as a non-editable pip install does (where
# PYTHONDONTWRITEBYTECODE is set, every process would otherwise compile every module)
$(STAMP): pyproject.toml
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,distributed]'
	$(BIN)/python -m compileall -q usdlattice
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/usdlattice apply samples/walk_still_sphere.usda --out build/demo --report build/demo/walk_still_sphere.report.json --render
	@echo "layers written to build/demo/"

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py $(BENCH_ARGS)

fuzz: $(STAMP)
	USDLATTICE_FUZZ_CASES=5000 $(BIN)/python -m pytest -q tests/test_fuzz.py

samples: $(STAMP)
	$(BIN)/python scripts/make_samples.py

# Blender (the bpy wheel, about 400 MB download, 1 GB installed) in its own venv; bpy 5.0
# wheels are for Python 3.11 only. bpy bundles its own USD, so the check runs pxr here
# and Blender there, in separate processes.
CLIENT_VENV := .venv-client
CLIENT_PY ?= $(shell command -v python3.11 2>/dev/null || echo $(PY))
CLIENT_STAMP := $(CLIENT_VENV)/.installed
BPY ?= bpy==5.0.1

$(CLIENT_STAMP):
	test -d $(CLIENT_VENV) || $(CLIENT_PY) -m venv $(CLIENT_VENV)
	@$(CLIENT_VENV)/bin/python -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "make client-check: bpy 5.0 needs Python 3.11; rm -r $(CLIENT_VENV) and pass CLIENT_PY=/path/to/python3.11")'
	$(CLIENT_VENV)/bin/python -m pip install -q --upgrade pip
	$(CLIENT_VENV)/bin/python -m pip install -q '$(BPY)'
	touch $(CLIENT_STAMP)

client-check: $(STAMP) $(CLIENT_STAMP)
	$(BIN)/python scripts/client_check.py --client-python $(CLIENT_VENV)/bin/python $(CLIENT_ARGS)

clean:
	rm -rf build

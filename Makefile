PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench fuzz samples clean

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,distributed]'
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

clean:
	rm -rf build

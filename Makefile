# Every target creates .venv on first use (pinned versions) and reuses it after.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out
export BENCH_OUT ?= bench-out

.PHONY: demo test test-fast extension bench bench-bake bench-fit bench-live bench-sizes bench-scale venv clean

venv: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements-dev.txt
	@touch $(STAMP)

demo: $(STAMP)
	./pvrt run phantom -o $(OUT)/demo.blend
	@echo "The .blend: $(OUT)/demo.blend  The report: $(OUT)/demo_report/index.html"

test: $(STAMP)
	$(PY) -m pytest tests -q

test-fast: $(STAMP)
	$(PY) -m pytest tests -q -m "not slow"

extension: $(STAMP)
	$(PY) tools/build_extension.py --out dist

bench-bake: $(STAMP)
	$(PY) benchmarks/bench_bake.py

bench-fit: $(STAMP)
	$(PY) benchmarks/bench_fit.py

bench-live: $(STAMP)
	$(PY) benchmarks/bench_live.py

bench-sizes: $(STAMP)
	$(PY) benchmarks/bench_sizes.py

bench-scale: $(STAMP)
	$(PY) benchmarks/bench_scale.py

# Every benchmark, each writing its JSON into bench-out/.
bench: bench-bake bench-fit bench-live bench-sizes

clean:
	rm -rf $(OUT) dist build .pytest_cache

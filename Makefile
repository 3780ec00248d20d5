# Every target creates the venv of its Blender line on first use (pinned versions) and reuses it
# after: .venv-<line>, from requirements/blender-<line>.txt (bpy, numpy) + requirements*.txt.
#   make test                 the suite on the default line (BLENDER below)
#   make test BLENDER=5.3     the suite on another line: 4.5, 5.0, 5.2 or 5.3
#   make test-all             the suite on every line, one after the other
# 4.5 and 5.0 run Python 3.11, 5.2 and 5.3 Python 3.13 (found on PATH or through pyenv).
# Not ?=: a BLENDER in the environment (often a Blender binary's path) does not change it.
BLENDER = 5.0
LINES := 4.5 5.0 5.2 5.3
ifeq ($(filter $(BLENDER),$(LINES)),)
$(error BLENDER=$(BLENDER) is not a supported Blender line; choose one of $(LINES))
endif
PYTHON_VERSION := $(if $(filter 4.5 5.0,$(BLENDER)),3.11,3.13)
VENV := .venv-$(BLENDER)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
REQUIREMENTS := requirements/blender-$(BLENDER).txt
OUT ?= out
export BENCH_OUT ?= bench-out

.PHONY: demo test test-fast test-all extension bench bench-bake bench-fit bench-live bench-sparse bench-sizes \
	bench-scale bench-colour-edit bench-estimate bench-clinical bench-image venv clean

venv: $(STAMP)

$(STAMP): $(REQUIREMENTS) requirements.txt requirements-dev.txt
	@test -x $(PY) || { python="$$(tools/find_python $(PYTHON_VERSION))" && \
		"$$python" -m venv $(VENV); }
	$(PY) -m pip install --quiet --disable-pip-version-check -r $(REQUIREMENTS) \
		-r requirements-dev.txt
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) tools/pvrt_main.py run phantom -o $(OUT)/demo.blend
	@echo "The .blend: $(OUT)/demo.blend  The report: $(OUT)/demo_report/index.html"

test: $(STAMP)
	$(PY) -m pytest tests -q

test-fast: $(STAMP)
	$(PY) -m pytest tests -q -m "not slow"

# Every line even if one fails; the last line adds up the counts of all lines.
test-all:
	@tools/test_all $(LINES)

extension: $(STAMP)
	$(PY) tools/build_extension.py --out dist

bench-bake: $(STAMP)
	$(PY) benchmarks/bench_bake.py

bench-fit: $(STAMP)
	$(PY) benchmarks/bench_fit.py

bench-live: $(STAMP)
	$(PY) benchmarks/bench_live.py

bench-sparse: $(STAMP)
	$(PY) benchmarks/bench_sparse.py

bench-sizes: $(STAMP)
	$(PY) benchmarks/bench_sizes.py

bench-scale: $(STAMP)
	$(PY) benchmarks/bench_scale.py

bench-colour-edit: $(STAMP)
	$(PY) benchmarks/bench_colour_edit.py

bench-estimate: $(STAMP)
	$(PY) benchmarks/bench_estimate.py

bench-clinical: $(STAMP)
	$(PY) benchmarks/bench_clinical.py

# Image PSNR of the modes fitted to BLEND (e.g. by ./pvrt fit BLEND --bytes 300,1200).
BLEND ?= bench-out/neghip/neghip.blend
bench-image: $(STAMP)
	$(PY) benchmarks/bench_image.py $(BLEND) --eevee

# Every benchmark, each writing its JSON into bench-out/.
bench: bench-bake bench-fit bench-live bench-sizes

clean:
	rm -rf $(OUT) dist build .pytest_cache

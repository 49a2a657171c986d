# CAPE-lite. `make setup` builds .venv/ here; every other target uses it.
# On the course's build machines torch is pinned to the local CPU build (TORCH_SPEC); elsewhere
# run `make setup TORCH_SPEC=torch` to take whatever pip picks for your platform.
PYTHON      ?= python3
VENV        ?= .venv
BIN         := $(VENV)/bin
TORCH_SPEC  ?= torch==2.13.0
EXTRAS      ?= course,test,compat
PROFILE     ?= course
# what `make test` runs the notebooks under (ci: seconds per notebook; CI runs exactly this)
TEST_PROFILE ?= ci
export VTK_DEFAULT_OPENGL_WINDOW ?= vtkOSOpenGLRenderWindow

.PHONY: sysdeps setup course demo test test-unit test-notebooks notebooks bench build-body sample clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# off-screen rendering needs OSMesa (Debian: libosmesa6); install it when we can
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libosmesa6 >/dev/null; \
		else echo "warning: libOSMesa not found; install libosmesa6 (Debian/Ubuntu) for off-screen rendering" >&2; fi; fi
	@if ! command -v chromium >/dev/null 2>&1; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null; \
		else echo "warning: chromium not found; the browser tests need it (apt-get install chromium fonts-dejavu-core)" >&2; fi; fi

setup: sysdeps $(BIN)/python
	$(BIN)/pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/pip install --quiet -e ".[$(EXTRAS)]"
	$(BIN)/python -c "import cape_lite, torch; print('cape_lite', cape_lite.__version__, '| torch', torch.__version__, '| bodies', cape_lite.shipped_bodies())"

course: setup
	cd notebooks && ../$(BIN)/jupyter lab

demo: setup
	$(BIN)/python -m cape_lite demo --out demo_out

# the README's test command: the unit tests, then every notebook under nbval with the ci profile,
# each half spread over as many single-threaded workers as there are CPUs (pytest -n auto: see
# conftest.py; CAPE_LITE_WORKERS=N overrides, -n 0 runs serially); what CI runs.
# `make test TEST_PROFILE=course` checks the notebooks at course sizes instead (tens of minutes).
# Budget: ≤ 10 min of tests on 2 idle cores, ≤ 15 min beside one busy core (benchmarks/bench_tests.py);
# a new test that does not fit is marked slow.
PYTEST_PARALLEL ?= -n auto --dist loadgroup
test: setup
	@$(MAKE) --no-print-directory test-unit test-notebooks

# the two halves (after `make setup`)
test-unit:
	CAPE_LITE_PROFILE=$(TEST_PROFILE) $(BIN)/python -m pytest tests -q $(PYTEST_PARALLEL)
test-notebooks:
	CAPE_LITE_PROFILE=$(TEST_PROFILE) $(BIN)/python -m pytest --nbval-lax --nbval-current-env notebooks -q -p no:cacheprovider $(PYTEST_PARALLEL)

# execute every notebook under the course profile and save its outputs (what is committed), with
# each one's wall time in notebooks/timings.json (chapter 00 runs last and prints them);
# `make notebooks NB=06_sampling_and_latent_space.ipynb` runs one
NB ?=
notebooks: setup
	$(BIN)/python scripts/run_notebooks.py --profile $(PROFILE) $(NB)

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

build-body: setup
	$(BIN)/pip install --quiet -e ".[assets]"
	$(BIN)/python -m cape_lite build-body --out data_samples/body

# the shipped SynthCAPE sample (the ci spec, with the drape's quality report): after any change
# of what the generator makes (SYNTH_VERSION)
sample: setup
	$(BIN)/python -m cape_lite synth --profile ci --report --force --out data_samples/synthcape/synthcape-sample.npz

clean:
	rm -rf demo_out .pytest_cache

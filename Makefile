# Two commands set everything up: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint study bench clean browser

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/voltzone demo --out out/demo

# the console's browser tests drive the system's Chromium (Debian's chromium and chromium-driver,
# no browser download); where they cannot be installed those tests are skipped and say why
browser:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	  (command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && \
	   (apt-get install -y -q chromium chromium-driver >/dev/null 2>&1 || \
	    (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium chromium-driver >/dev/null 2>&1))) || \
	  echo "chromium and chromedriver are not installed: the console's browser tests will be skipped"

# both cores: a file's tests on one worker (they share its fixtures), the docs commands spread
test: $(STAMP) browser
	$(BIN)/ruff check voltzone tests bench
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup --durations=12

lint: $(STAMP)
	$(BIN)/ruff check voltzone tests bench

# the full Monte Carlo study (100 cases x 12 steps, every model; resumes an interrupted run)
study: $(STAMP)
	$(BIN)/voltzone study --cases 100 --steps 12 --seed 1 --out out/study
	$(BIN)/python -m pytest -q -m slow || test $$? -eq 5  # exit 5: no slow test collected

bench: $(STAMP)
	$(BIN)/python bench/pf.py
	$(BIN)/python bench/centralized.py
	$(BIN)/python bench/zones.py
	$(BIN)/python bench/decentralized.py
	$(BIN)/python bench/decentralized.py --case case118 --start 12
	$(BIN)/python bench/integer_sweep.py
	$(BIN)/python bench/n1_rezone.py
	$(BIN)/python bench/signing.py
	$(BIN)/python bench/study_dask.py
	$(BIN)/python -m pip install --quiet -e '.[test,pegase]'  # case1354pegase comes from pandapower
	$(BIN)/python bench/scale.py
	$(BIN)/python bench/record.py  # docs/results.md from the records in bench/results

clean:
	rm -rf $(VENV) out .pytest_cache

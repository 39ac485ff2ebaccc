# Two commands do all the set-up: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench venv clean

venv: $(STAMP)

# Re-install when the project's dependencies change.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# Two workers, a test file per worker at a time (module fixtures such as the quick fault
# study run once); `$(PY) -m pytest` alone runs them one by one.
test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadfile

demo: $(STAMP)
	$(VENV)/bin/hil demo

bench: $(STAMP)
	$(VENV)/bin/hil bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

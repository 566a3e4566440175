# The two commands of the README. Each builds its own virtual environment in .venv
# (ignored by git) from the package registries, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test bench clean

$(VENV)/.core: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[plot]'
	touch $@

$(VENV)/.test: $(VENV)/.core
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

$(VENV)/.bench: $(VENV)/.test
	$(PY) -m pip install --quiet -e '.[bench]'
	touch $@

demo: $(VENV)/.core
	$(PY) -m jaxstab demo

# The robustness suite runs in a process of its own: it compiles many shapes, and the rest of
# the suite then starts from a fresh XLA state (one run of everything in one process ended in
# a segmentation fault inside XLA's compiler).
test: $(VENV)/.test
	$(PY) -m pytest -q -p no:cacheprovider --ignore=tests/test_robustness.py
	$(PY) -m pytest -q -p no:cacheprovider tests/test_robustness.py

bench: $(VENV)/.bench
	$(PY) -m jaxstab bench

clean:
	rm -rf $(VENV)

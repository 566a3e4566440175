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

# Each test module runs in a pytest process of its own, so that every module starts from a fresh
# XLA state: after many compilations in one process, XLA's CPU compiler has twice ended in a
# segmentation fault (once after the robustness suite, once in tests/test_solver.py after the
# modules before it); each module alone passes. The modules run TEST_JOBS at a time (default:
# one per CPU core; most of their time is single-threaded compilation), slowest first.
TEST_MODULES := $(sort $(wildcard tests/test_*.py))
TEST_JOBS ?= 0
test: $(VENV)/.test
	$(PY) tools/run_test_modules.py --jobs $(TEST_JOBS) $(TEST_MODULES)

bench: $(VENV)/.bench
	$(PY) -m jaxstab bench

clean:
	rm -rf $(VENV)

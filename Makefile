# The two commands of the README. Each builds its own virtual environment in .venv
# (ignored by git) from the package registries, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test test-sanitize fuzz-sanitize lint docs bench clean

# (the fuzz drivers and their data are not part of the library: editing them rebuilds nothing)
$(VENV)/.core: pyproject.toml setup.py $(filter-out csrc/fuzz_%.cc,$(wildcard csrc/*.cc csrc/*.h csrc/*.def))
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[plot]'
	touch $@

# An extra's packages alone: pip install -e '.[test]' would build the native kernels again.
EXTRA = $$($(PY) -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['$(1)']))")

$(VENV)/.test: $(VENV)/.core
	$(PY) -m pip install --quiet $(call EXTRA,test)
	touch $@

$(VENV)/.lint: $(VENV)/.core
	$(PY) -m pip install --quiet $(call EXTRA,lint)
	touch $@

$(VENV)/.docs: $(VENV)/.core
	$(PY) -m pip install --quiet $(call EXTRA,docs)
	touch $@

$(VENV)/.bench: $(VENV)/.test
	$(PY) -m pip install --quiet $(call EXTRA,bench)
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

# The native kernels under AddressSanitizer and UndefinedBehaviorSanitizer: a fuzz driver of each
# kernel alone (csrc/fuzz_main.cc: the grasp LP; csrc/fuzz_contact.cc: the contact SOCP and
# pyramid LP), then the native test modules (the IK's among them) and the grasp-LP, screen and contact fuzz tests of
# the robustness suite (the tests that reach the kernels; the contact solver's default on the
# CPU is native) against a sanitized build of the library (loaded through JAXSTAB_NATIVE_LIB,
# the sanitizer runtimes preloaded into Python). Any report aborts the run.
CXX ?= g++
SAN_DIR := build/sanitize
SAN_FLAGS := -std=c++17 -O1 -g -fno-omit-frame-pointer -Wno-psabi -fsanitize=address,undefined \
	-fno-sanitize-recover=undefined
# the grasp LP's sources (csrc/margin_lp.h says which holds what), then the others
LP_SOURCES := csrc/margin_lp.cc csrc/lp_family.cc csrc/lp_smooth.cc
NATIVE_SOURCES := $(LP_SOURCES) csrc/ffi.cc csrc/contact_socp.cc csrc/contact_ffi.cc csrc/ik_dls.cc
# Each fuzz driver also checks INVALID_INPUT on every bad entry, the balance of the returned
# wrenches, and the stored reference answers of csrc/fuzz_refs_*.txt (tools/make_native_refs.py).
test-sanitize: $(VENV)/.test
	mkdir -p $(SAN_DIR)
	$(CXX) $(SAN_FLAGS) -Icsrc $(LP_SOURCES) csrc/fuzz_main.cc -o $(SAN_DIR)/fuzz
	$(SAN_DIR)/fuzz 100000 1 csrc/fuzz_refs_lp.txt
	$(CXX) $(SAN_FLAGS) -Icsrc csrc/contact_socp.cc csrc/fuzz_contact.cc -o $(SAN_DIR)/fuzz_contact
	$(SAN_DIR)/fuzz_contact 100000 1 csrc/fuzz_refs_contact.txt
	$(CXX) $(SAN_FLAGS) -fPIC -shared -isystem "$$($(PY) -c 'import jax; print(jax.ffi.include_dir())')" \
		$(NATIVE_SOURCES) -o $(SAN_DIR)/libjaxstab_native.so
	LD_PRELOAD="$$($(CXX) -print-file-name=libasan.so) $$($(CXX) -print-file-name=libubsan.so)" \
		ASAN_OPTIONS=detect_leaks=0 JAXSTAB_NATIVE_LIB=$(CURDIR)/$(SAN_DIR)/libjaxstab_native.so \
		$(PY) -m pytest -q -p no:cacheprovider tests/test_native.py tests/test_contact_native.py \
		tests/test_ik_native.py tests/test_robustness.py \
		-k "not determinism and not rigid_motion and not agrees_with_the_jax_backend"

# The two fuzz drivers alone under ASan + UBSan, a short run (the CI's: .ci/run), no Python
# needed: FUZZ_N problems each (default 3000) with a seed from FUZZ_SEED (default 1).
FUZZ_N ?= 3000
FUZZ_SEED ?= 1
FUZZ_DIR := build/fuzz-sanitize
# -O0: the LP kernel's sanitized build takes 1 min so (-O1: 4 min on this machine, loaded)
FUZZ_FLAGS := $(subst -O1,-O0,$(SAN_FLAGS))
fuzz-sanitize:
	mkdir -p $(FUZZ_DIR)
	$(CXX) $(FUZZ_FLAGS) -Icsrc csrc/contact_socp.cc csrc/fuzz_contact.cc -o $(FUZZ_DIR)/fuzz_contact
	$(FUZZ_DIR)/fuzz_contact $(FUZZ_N) $(FUZZ_SEED) csrc/fuzz_refs_contact.txt
	$(CXX) $(FUZZ_FLAGS) -Icsrc $(LP_SOURCES) csrc/fuzz_main.cc -o $(FUZZ_DIR)/fuzz
	$(FUZZ_DIR)/fuzz $(FUZZ_N) $(FUZZ_SEED) csrc/fuzz_refs_lp.txt

# ruff (pycodestyle, pyflakes, bugbear; and the formatting: `ruff format` makes it) over the
# repository and mypy over the package, all configured in pyproject.toml; then the package's
# layering (tools/check_layout.py: module sizes, layers, import cycles, private names across
# layers).
lint: $(VENV)/.lint
	$(VENV)/bin/ruff check
	$(VENV)/bin/ruff format --check
	$(PY) -m mypy
	$(PY) tools/check_layout.py

# The API reference from the docstrings (docs/api/_build/index.html). Every warning is an
# error, nitpicky: a cross-reference to a jaxstab name that does not exist fails the build.
# (-E: every page read again, so that a warning of an unchanged module is not hidden by the
# last build's pickled state: the same answer as on a fresh clone)
docs: $(VENV)/.docs
	$(PY) -m sphinx -E -W --keep-going -n -q -b html docs/api docs/api/_build

# Exactly the commands whose figures benchmarks/RESULTS.md quotes, one per section, each writing
# its benchmarks/results/*.json (about 40 min; the figures count only from an otherwise idle
# machine, see RESULTS.md). `jaxstab bench --quick` is the small smoke run.
bench: $(VENV)/.bench
	$(PY) benchmarks/solver.py --n 10000 --peers jaxstab32,jaxstab32_1t,jaxstab64,highs,daqp \
		--rounds 9 --accuracy-frac 0.005
	$(PY) benchmarks/screening.py --n 10000 --seq-n 300 --exact-n 0 --rounds 5
	$(PY) benchmarks/time_to_answer.py --rounds 5 --demo-rounds 1
	$(PY) benchmarks/contacts.py --n 10000 --ref 1000 --rounds 7
	$(PY) benchmarks/kinematics.py --rounds 5
	$(PY) benchmarks/refine.py --n 300 --steps 60 --rounds 5

clean:
	rm -rf $(VENV)

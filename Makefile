# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test install generated bench embedded clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The main job: compile the paper's example and simulate it in closed loop, the paper's
# Algorithm 3 beside newton on acados' problem (the script compiles that one into
# out/quadrotor_attitude_newton); a Table I analogue and out/quadrotor_attitude/demo.png.
demo: $(STAMP)
	$(BIN)/gdnmpc-gen check specs/quadrotor_attitude.yaml
	$(BIN)/gdnmpc-gen compile specs/quadrotor_attitude.yaml -o out/quadrotor_attitude
	$(BIN)/python examples/quadrotor_demo.py out/quadrotor_attitude

# One pytest-xdist worker per core, tests handed out one at a time in collection order, the
# slowest first (tests/conftest.py SLOW_FIRST), so that no core idles at the end; the tests of
# a costly module fixture together on one worker (xdist_group, conftest ONE_WORKER).
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadgroup --no-loadscope-reorder

# Regenerate the committed golden output after a reviewed template change.
generated: $(STAMP)
	for s in specs/*.yaml; do $(BIN)/gdnmpc-gen compile $$s -o generated/$$(basename $$s .yaml) || exit 1; done

# Every spec's float self-test on a Cortex-M4F under QEMU, with code size and stack
# (needs gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm; see docs/embedded.md).
embedded: $(STAMP)
	$(BIN)/python tools/embedded.py

bench: $(STAMP)
	$(BIN)/python bench/derivation.py
	$(BIN)/python bench/step.py

clean:
	rm -rf $(VENV) out build dist

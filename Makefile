# exo: every target creates the environment it needs (.venv) from requirements.lock.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out
SEED   ?= 0

.PHONY: setup test lint bench reproduce clean sample

setup: $(STAMP)

# torch is pinned (requirements.lock says torch==2.13.0): pip takes the CPU build that lies
# on this machine's disk; an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
	$(BIN)/python -c "import exocli, torch, pybullet, proxsuite, mcap, qpsolvers, typer" > /dev/null
	touch $(STAMP)

# pytest exit code 5 (no tests collected) is a failure here, as any non-zero code.
test: setup
	$(BIN)/python -m pytest -q tests

lint: setup
	$(BIN)/ruff check exocli tests benchmarks

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# The paper reproduction with its default data; later stages are added as they land.
reproduce: setup
	mkdir -p $(OUT)
	$(BIN)/exo record -o $(OUT)/demos.mcap --seed $(SEED) --quiet
	$(BIN)/exo fit-promp $(OUT)/demos.mcap -o $(OUT)/promp.mcap --plot $(OUT)/figures
	$(BIN)/exo identify-friction $(OUT)/promp.mcap -o $(OUT)/friction.mcap --seed $(SEED) --plot $(OUT)/figures --quiet
	$(BIN)/exo train-grader $(OUT)/demos.mcap -o $(OUT)/grader.mcap --seed $(SEED) --quiet
	$(BIN)/exo record -o $(OUT)/healthy_heldout.mcap --seed $(SEED) --repetitions 3 --first-repetition 7 --quiet
	$(BIN)/exo record -o $(OUT)/patient.mcap --seed $(SEED) --repetitions 3 --first-repetition 7 --wearer damped-elbow --quiet
	$(BIN)/exo grade $(OUT)/healthy_heldout.mcap --grader $(OUT)/grader.mcap -o $(OUT)/healthy_heldout_graded.mcap
	$(BIN)/exo grade $(OUT)/patient.mcap --grader $(OUT)/grader.mcap -o $(OUT)/patient_graded.mcap
	$(BIN)/exo update-promp $(OUT)/promp.mcap $(OUT)/patient.mcap -o $(OUT)/promp_1.mcap
	$(BIN)/exo inspect $(OUT)/demos.mcap

# The committed sample (sample_sessions/README.md says how it is made).
sample: setup
	$(BIN)/exo record -o sample_sessions/demos.mcap --seed 0 --quiet
	$(BIN)/exo fit-promp sample_sessions/demos.mcap -o sample_sessions/promp.mcap

clean:
	rm -rf $(OUT) .pytest_cache .ruff_cache

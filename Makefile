# exo: every target creates the environment it needs (.venv) from requirements.lock.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out
SEED   ?= 0

.PHONY: setup test lint bench reproduce profiles robustness clean sample wheel wheel-check

setup: $(STAMP)

# pip install -e . also compiles the C extensions exocli.sim._plantcore and
# exocli.runtime._observercore (setup.py; gcc and the Python headers are needed), and again
# when their source changes.
# torch is pinned (requirements.lock says torch==2.13.0): pip takes the CPU build that lies
# on this machine's disk; an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): requirements.lock pyproject.toml setup.py exocli/sim/_plantcore.c exocli/runtime/_observercore.c exocli/_cshared.h
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps -e .
	$(BIN)/python -c "import exocli, exocli.sim._plantcore, exocli.runtime._observercore, torch, pybullet, proxsuite, mcap, qpsolvers, typer, zmq, ray, foxglove, fastjsonschema, daqp, mcap_ros2" > /dev/null
	touch $(STAMP)

# pytest exit code 5 (no tests collected) is a failure here, as any non-zero code.
# Then the installed wheel is checked (wheel-check), so CI exercises the package too.
test: setup
	$(BIN)/python -m pytest -q tests
	$(MAKE) --no-print-directory wheel-check

# The wheel, and a check that it works where it is installed: built into dist/ (pip wheel,
# which builds the C extensions), installed into a venv of its own ($(WHEEL_VENV)) with its
# declared dependencies pinned to requirements.lock (-c: a dependency missing from
# pyproject.toml is missing there too), and run from a folder outside the source tree.
# The venv is made again only when the lock or pyproject.toml change (torch takes a
# while to install); the wheel is rebuilt and reinstalled when the package changes.
WHEEL_VENV   := build/wheel-venv
WHEEL_INPUTS := pyproject.toml setup.py $(shell find exocli -type f \( -name '*.py' \
	-o -name '*.c' -o -name '*.h' -o -name '*.json' -o -name '*.toml' -o -name py.typed \) \
	-not -path '*/__pycache__/*')
PIP_QUIET    := --quiet --disable-pip-version-check

wheel: dist/.wheel

dist/.wheel: $(WHEEL_INPUTS)
	rm -rf dist/exocli-*.whl build/lib.* build/bdist.* build/temp.*
	$(PYTHON) -m pip wheel $(PIP_QUIET) --no-deps -w dist .
	touch $@

$(WHEEL_VENV)/.created: requirements.lock pyproject.toml
	rm -rf $(WHEEL_VENV)
	$(PYTHON) -m venv $(WHEEL_VENV)
	touch $@

$(WHEEL_VENV)/.installed: $(WHEEL_VENV)/.created dist/.wheel
	$(WHEEL_VENV)/bin/python -m pip uninstall $(PIP_QUIET) --yes exocli
	$(WHEEL_VENV)/bin/python -m pip install $(PIP_QUIET) -c requirements.lock dist/exocli-*.whl
	$(WHEEL_VENV)/bin/python -m pip check
	touch $@

wheel-check: $(WHEEL_VENV)/.installed
	@set -e; venv=$(abspath $(WHEEL_VENV)); src=$(CURDIR); d=$$(mktemp -d); \
	trap 'rm -rf "$$d"' EXIT; cd "$$d"; \
	where=$$("$$venv/bin/python" -c "import exocli; print(exocli.__file__)"); \
	case "$$where" in "$$src"/exocli/*) echo "wheel-check: exocli imported from the source tree \
	($$where), not from the wheel" >&2; exit 1;; esac; \
	echo "wheel-check: exocli from $$where, running in $$d"; \
	"$$venv/bin/exo" record -o d.mcap --subjects 1 --repetitions 2 --quiet; \
	"$$venv/bin/exo" fit-promp d.mcap -o p.mcap; \
	"$$venv/bin/exo" inspect p.mcap; \
	"$$venv/bin/exo" inspect --check d.mcap; \
	"$$venv/bin/python" -c "import exocli, sys; from exocli import read_mcap; \
	f = read_mcap('p.mcap'); print('python api: exocli', exocli.__version__, len(f.messages['/promp/band']), 'band samples')"; \
	echo "wheel-check: ok"

# ruff, then the type check of the package (mypy, [tool.mypy] in pyproject.toml: the whole
# package with every body checked, the runtime fully annotated, the per-module exceptions
# listed there); mypy and the stubs come from requirements-dev.lock, installed as for
# make mutation ($(VENV)/.installed-dev)
DEV_STAMP := $(VENV)/.installed-dev
lint: $(DEV_STAMP)
	$(BIN)/ruff check exocli tests benchmarks
	$(BIN)/mypy

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# The paper reproduction with its default data (README "The pipeline" says what each step
# makes), then the paper's own setting beside it (reproduce-paper). PATIENT, MAX_IT and
# SEED can be set: make reproduce PATIENT=weak-shoulder. iterate's learning settings are
# its defaults (--preset default); FORGET, STOP, TIMING and BAND override them.
PATIENT ?= damped-elbow
MAX_IT  ?= 43
FORGET  ?=
# the grader's score weights (train-grader --state-weight/--torque-weight, same defaults):
# STATE_W=0 TORQUE_W=1 scores the interaction torque given the joint state; STATE_W=1
# TORQUE_W=0.25 the transparent-mode weights (README, "Interactive learning")
STATE_W  ?= 0
TORQUE_W ?= 1
# update-promp --timing (patient / plan), iterate --stop-window (1: the paper's rule) and
# --band-width (fitted / updated); empty: the preset's
TIMING   ?=
STOP     ?=
BAND     ?=
# Your own demonstrations (docs/your-data.md): DEMOS=FILE (import-csv / import-mcap output)
# replaces the recording: the ProMP is fitted on FILE (TIME_SCALE=F: F times slower,
# fit-promp --time-scale) and the simulated subjects record the plan's task (exo record
# --task promp.mcap) for their own plans. TASK: what record's subjects perform without
# DEMOS (drink, reach, or a demonstration / ProMP file to take the task from).
DEMOS      ?=
TIME_SCALE ?=
TASK       ?= drink
# The paper setting's initial ProMP: the first PAPER_DEMOS demonstrations (the paper's 7;
# a DEMOS file with fewer needs PAPER_DEMOS=N, or make reproduce-default alone)
PAPER_DEMOS ?= 7
FIT_OPTS    = --plot $(OUT)/figures $(if $(TIME_SCALE),--time-scale $(TIME_SCALE))
RECORD_TASK = $(if $(DEMOS),$(OUT)/promp.mcap,$(TASK))
REPORT_DEMOS = $(or $(DEMOS),$(OUT)/demos.mcap)
# The grader's healthy people: GRADER_SUBJECTS simulated subjects, calibrated on a quarter
# of everyone's demonstrations (SPLIT=subjects: on a quarter of the people, held out of
# training; docs/decisions.md, "Grader calibrated on held-out people"), each guided
# GRADER_REPS times along the ProMP mean and GRADER_REPS times along his own plan
# (fit-promp --subject on $(OUT)/grader_demos.mcap, their recording of RECORD_TASK;
# README "exo train-grader"):
# $(call healthy_sessions,DEMOS,PROMP,FRICTION,PREFIX,SEED) writes PREFIXhealthy_session_S,
# PREFIXpromp_own_S and PREFIXhealthy_own_S (.mcap, S = 0 .. GRADER_SUBJECTS-1) one after
# the other (make sample; make reproduce has the same commands as steps of its graph);
# $(call healthy_files,PREFIX) lists the sessions for train-grader.
GRADER_SUBJECTS ?= 3
GRADER_REPS     ?= 7
SPLIT           ?= demonstrations
SUBJECT_IDS = $(shell seq 0 $$(($(GRADER_SUBJECTS) - 1)))
healthy_sessions = $(BIN)/exo record -o $(4)grader_demos.mcap --subjects $(GRADER_SUBJECTS) --task $(RECORD_TASK) --seed $(5) --quiet && \
	for s in $(SUBJECT_IDS); do \
	  $(BIN)/exo run-session --promp $(2) --friction $(3) --patient healthy --subject $$s --repetitions $(GRADER_REPS) --seed $(5) --no-mpc -o $(4)healthy_session_$$s.mcap --quiet && \
	  $(BIN)/exo fit-promp $(1) --subject S$$((s + 1)) -o $(4)promp_own_$$s.mcap && \
	  $(BIN)/exo run-session --promp $(4)promp_own_$$s.mcap --friction $(3) --patient healthy --subject $$s --repetitions $(GRADER_REPS) --seed $(5) --no-mpc -o $(4)healthy_own_$$s.mcap --quiet || exit 1; \
	done
healthy_files = $(foreach s,$(SUBJECT_IDS),$(1)healthy_session_$(s).mcap $(1)healthy_own_$(s).mcap)
# iterate's learning options given on the command line (none: the preset's)
LEARN = $(if $(FORGET),--forgetting $(FORGET)) $(if $(TIMING),--timing $(TIMING)) \
	$(if $(STOP),--stop-window $(STOP)) $(if $(BAND),--band-width $(BAND))

# make reproduce runs its steps as a graph on JOBS cores (make -j, default 2): each step
# below is one target that waits only for the files it reads, so the recording of the
# grader's people, the healthy sessions, the two train-graders and the two iterate runs
# (default, paper) run side by side. Each step's output is printed whole when it ends
# (--output-sync); a failing step stops make reproduce: make starts no new step, lets the
# running one end, names the failed step with its exit code ("Error N") and exits with 2.
# The steps always run (as before), the outputs are those of a run one step at a time.
JOBS ?= 2
STEPS = $(MAKE) --no-print-directory -j$(JOBS) --output-sync=target
HEALTHY_STEPS = $(foreach s,$(SUBJECT_IDS),_reproduce-healthy-$(s) _reproduce-healthy-own-$(s))
# make reproduce-paper on the data of an earlier make reproduce-default: the paper's steps only
PAPER_ONLY ?=
UPSTREAM = $(if $(PAPER_ONLY),,$(1))

.PHONY: reproduce-default reproduce-paper _reproduce-dir _reproduce-promp _reproduce-demos \
	_reproduce-friction _reproduce-grader-demos _reproduce-grader _reproduce-iterate \
	_reproduce-promp-paper _reproduce-grader-paper _reproduce-iterate-paper \
	_reproduce-report-paper _reproduce-report _reproduce-default \
	$(HEALTHY_STEPS) $(foreach s,$(SUBJECT_IDS),_reproduce-own-$(s))
reproduce: setup
	$(STEPS) _reproduce-report

reproduce-default: setup
	$(STEPS) _reproduce-default

reproduce-paper: setup
	if test -f $(OUT)/healthy_own_0.mcap; then $(STEPS) _reproduce-report-paper PAPER_ONLY=1; \
	else $(STEPS) _reproduce-default _reproduce-report-paper; fi

_reproduce-dir:
	mkdir -p $(OUT)

# the ProMP (and, without DEMOS, the recording it is fitted on)
_reproduce-promp: _reproduce-dir
ifeq ($(DEMOS),)
	$(BIN)/exo record -o $(OUT)/demos.mcap --task $(TASK) --seed $(SEED) --quiet
	$(BIN)/exo fit-promp $(OUT)/demos.mcap -o $(OUT)/promp.mcap $(FIT_OPTS)
else
	$(BIN)/exo fit-promp $(DEMOS) -o $(OUT)/promp.mcap $(FIT_OPTS)
endif

# with DEMOS: the simulated subjects' recording of the plan's task
_reproduce-demos: _reproduce-promp
ifneq ($(DEMOS),)
	$(BIN)/exo record -o $(OUT)/demos.mcap --task $(OUT)/promp.mcap --seed $(SEED) --quiet
endif

_reproduce-friction: _reproduce-promp
	$(BIN)/exo identify-friction $(OUT)/promp.mcap -o $(OUT)/friction.mcap --seed $(SEED) --plot $(OUT)/figures --quiet

# the grader's healthy people (the steps of $(call healthy_sessions,...), one target each)
_reproduce-grader-demos: $(if $(DEMOS),_reproduce-promp,_reproduce-dir)
	$(BIN)/exo record -o $(OUT)/grader_demos.mcap --subjects $(GRADER_SUBJECTS) --task $(RECORD_TASK) --seed $(SEED) --quiet

$(foreach s,$(SUBJECT_IDS),_reproduce-own-$(s)): _reproduce-own-%: _reproduce-grader-demos
	$(BIN)/exo fit-promp $(OUT)/grader_demos.mcap --subject S$$(($* + 1)) -o $(OUT)/promp_own_$*.mcap

$(foreach s,$(SUBJECT_IDS),_reproduce-healthy-$(s)): _reproduce-healthy-%: _reproduce-friction
	$(BIN)/exo run-session --promp $(OUT)/promp.mcap --friction $(OUT)/friction.mcap --patient healthy --subject $* --repetitions $(GRADER_REPS) --seed $(SEED) --no-mpc -o $(OUT)/healthy_session_$*.mcap --quiet

$(foreach s,$(SUBJECT_IDS),_reproduce-healthy-own-$(s)): _reproduce-healthy-own-%: _reproduce-own-% _reproduce-friction
	$(BIN)/exo run-session --promp $(OUT)/promp_own_$*.mcap --friction $(OUT)/friction.mcap --patient healthy --subject $* --repetitions $(GRADER_REPS) --seed $(SEED) --no-mpc -o $(OUT)/healthy_own_$*.mcap --quiet

_reproduce-grader: $(HEALTHY_STEPS)
	$(BIN)/exo train-grader $(call healthy_files,$(OUT)/) -o $(OUT)/grader.mcap --seed $(SEED) --state-weight $(STATE_W) --torque-weight $(TORQUE_W) --split $(SPLIT) --quiet

_reproduce-iterate: _reproduce-grader _reproduce-friction _reproduce-promp
	$(BIN)/exo iterate --promp $(OUT)/promp.mcap --grader $(OUT)/grader.mcap --friction $(OUT)/friction.mcap --patient $(PATIENT) -d $(OUT)/run --max-iterations $(MAX_IT) $(LEARN) --seed $(SEED) --quiet

_reproduce-default: _reproduce-iterate _reproduce-demos

# The paper's setting (exo iterate --preset paper: Sec. V-C read literally) on the data of
# make reproduce: the ProMP of 7 of its demonstrations, a grader scoring state and torque
# (--state-weight 1 --torque-weight 1) on the same healthy sessions, every session one more
# demonstration with nothing forgotten, stop at the first session below 2 deg; into
# $(OUT)/run_paper and $(OUT)/report_paper.
_reproduce-promp-paper: $(call UPSTREAM,_reproduce-promp _reproduce-demos)
	$(BIN)/exo fit-promp $(REPORT_DEMOS) --demos $(PAPER_DEMOS) $(if $(TIME_SCALE),--time-scale $(TIME_SCALE)) -o $(OUT)/promp_paper.mcap

_reproduce-grader-paper: $(call UPSTREAM,$(HEALTHY_STEPS))
	$(BIN)/exo train-grader $(call healthy_files,$(OUT)/) -o $(OUT)/grader_paper.mcap --seed $(SEED) --state-weight 1 --torque-weight 1 --split $(SPLIT) --quiet

_reproduce-iterate-paper: _reproduce-promp-paper _reproduce-grader-paper $(call UPSTREAM,_reproduce-friction)
	$(BIN)/exo iterate --preset paper --promp $(OUT)/promp_paper.mcap --grader $(OUT)/grader_paper.mcap --friction $(OUT)/friction.mcap --patient $(PATIENT) -d $(OUT)/run_paper --max-iterations $(MAX_IT) --seed $(SEED) --quiet

_reproduce-report-paper: _reproduce-iterate-paper
	$(BIN)/exo report $(OUT)/run_paper -o $(OUT)/report_paper --demos $(REPORT_DEMOS) --mpc-trials 0 --quiet

_reproduce-report: _reproduce-default _reproduce-report-paper
	$(BIN)/exo report $(OUT)/run -o $(OUT)/report --friction $(OUT)/friction.mcap --demos $(REPORT_DEMOS) --beside $(OUT)/report_paper --quiet

# Every shipped impaired profile through iterate (at most 100 sessions) and report, on the
# models of make reproduce: the cohort study studies/profiles.toml (exo cohort, docs/cohort.md;
# the cells run in parallel on a local Ray instance, WORKERS=N caps them, ADDRESS=HOST:PORT
# runs them on a Ray cluster); out/profiles/summary.md is the table of the README.
IMPAIRED ?= damped-elbow weak-shoulder spastic-elbow spasm
WORKERS  ?=
ADDRESS  ?=
# exo cohort's options from the variables above (a TOML array: a trailing comma is valid)
COHORT_SET = --models $(OUT) --set "patients.profiles=[$$(printf '"%s",' $(IMPAIRED))]" \
	--set settings.forgetting=$(or $(FORGET),0.8) --set settings.timing=$(or $(TIMING),patient) \
	--set settings.stop_window=$(or $(STOP),3) --set settings.band_width=$(or $(BAND),fitted) \
	$(if $(WORKERS),--workers $(WORKERS)) $(if $(ADDRESS),--address $(ADDRESS))
profiles: setup
	test -f $(OUT)/grader.mcap || $(MAKE) reproduce
	$(BIN)/exo cohort studies/profiles.toml -d $(OUT)/profiles $(COHORT_SET) --set "study.seeds=[$(SEED)]"

# The same for several seeds of each profile (the seed draws the patient: his traits, his
# trial-to-trial variation, and the sensor noise; the models stay those of make reproduce):
# studies/robustness.toml into out/robustness/summary.md, with a count per profile of the
# seeds in which the individualized model is lower. About 4 min per seed on this machine.
SEEDS ?= 0 1 2 3
robustness: setup
	test -f $(OUT)/grader.mcap || $(MAKE) reproduce
	$(BIN)/exo cohort studies/robustness.toml -d $(OUT)/robustness $(COHORT_SET) --set "study.seeds=[$$(printf '%s,' $(SEEDS))]"

# A population study (studies/population.toml: 24 virtual patients with drawn impairments x
# 2 forgetting factors) on the models of make reproduce: out/cohort/cells.csv, summary.md,
# figures/. COHORT=another spec; WORKERS and ADDRESS as for make profiles.
COHORT ?= studies/population.toml
.PHONY: cohort
cohort: setup
	test -f $(OUT)/grader.mcap || $(MAKE) reproduce
	$(BIN)/exo cohort $(COHORT) -d $(OUT)/cohort --models $(OUT) $(if $(WORKERS),--workers $(WORKERS)) $(if $(ADDRESS),--address $(ADDRESS))

# The committed sample (sample_sessions/README.md says how it is made).
sample: setup
	$(BIN)/exo record -o sample_sessions/demos.mcap --seed 0 --quiet
	$(BIN)/exo fit-promp sample_sessions/demos.mcap -o sample_sessions/promp.mcap
	$(BIN)/exo identify-friction sample_sessions/promp.mcap -o sample_sessions/friction.mcap --seed 0 --quiet
	$(call healthy_sessions,/tmp/exo_sample_grader_demos.mcap,sample_sessions/promp.mcap,sample_sessions/friction.mcap,/tmp/exo_sample_,0)
	$(BIN)/exo train-grader $(call healthy_files,/tmp/exo_sample_) -o sample_sessions/grader.mcap --seed 0 --quiet
	rm -f /tmp/exo_sample_healthy_*.mcap /tmp/exo_sample_promp_own_*.mcap /tmp/exo_sample_grader_demos.mcap
	$(BIN)/exo run-session --promp sample_sessions/promp.mcap --grader sample_sessions/grader.mcap --friction sample_sessions/friction.mcap --patient damped-elbow --seed 0 -o sample_sessions/session_damped-elbow.mcap --quiet

clean:
	rm -rf $(OUT) .pytest_cache .ruff_cache build dist

# docs/results.md and the README's results table from $(OUT): the run of make reproduce, and
# make profiles / make robustness / $(OUT)/bench.txt when present ((date -u; make bench) >
# out/bench.txt). make results OUT=sample_sessions regenerates the committed ones.
.PHONY: results
results: setup
	$(BIN)/exo results $(OUT) -o docs/results.md --readme README.md

# ---------------------------------------------------------------- mutation testing
# make mutation [MODULE=safety|impedance|mpc|observer|friction|promp] (docs/testing.md):
# mutmut 3 (requirements-dev.lock, installed here, not by make test) on a copy of the tree
# in build/mutation (its mutants/ folder lives there); [tool.mutmut] in pyproject.toml
# says which tests run. Prints the kill rate per module and every surviving mutant.
# Not part of make test. MUT_JOBS workers (nice'd), each mutant under a CPU-time limit
# (timeout_multiplier / timeout_constant of [tool.mutmut]).
MODULE   ?= safety impedance mpc observer friction promp
MUT_JOBS ?= 2
MUT_DIR  := build/mutation
MUT_STAMP := $(VENV)/.installed-dev
# the functions mutated per module (mutmut's mutant names, fnmatch patterns)
MUT_safety    := 'exocli.safety.*'
MUT_impedance := 'exocli.impedance.*'
MUT_mpc       := 'exocli.mpc.x_build_qp__*' 'exocli.mpc.x__template__*' \
                 'exocli.mpc.x__tick_terms__*' 'exocli.mpc.x__assemble__*' \
                 'exocli.mpc.x__validated__*' 'exocli.mpc.x__consts__*' \
                 'exocli.mpc.x__limits__*' 'exocli.mpc.x_band_barrier__*' \
                 'exocli.mpc.x__approach_speed__*' 'exocli.mpc.x_dynamics_matrices__*' \
                 'exocli.mpc.x_score_drift__*' 'exocli.mpc.xǁQPProblemǁ*' \
                 'exocli.mpc.xǁMPCConfigǁ*'
MUT_observer  := 'exocli.observer.*'
MUT_friction  := 'exocli.friction.x_regressor__*' 'exocli.friction.x_friction_curve__*' \
                 'exocli.friction.x_friction_curve_l__*' 'exocli.friction.x__row_l__*' \
                 'exocli.friction.x_friction_curve_of__*' 'exocli.friction.xǁFrictionModelǁ*'
MUT_promp     := 'exocli.promp.x_update_promp__*' 'exocli.promp.x__weights_from_stats__*' \
                 'exocli.promp.x__noise_from_stats__*' 'exocli.promp.x__duration_std__*'

.PHONY: mutation
$(MUT_STAMP): $(STAMP) requirements-dev.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements-dev.lock
	touch $(MUT_STAMP)

mutation: $(MUT_STAMP)
	rm -rf $(MUT_DIR) && mkdir -p $(MUT_DIR)
	cp -r exocli tests schemas pyproject.toml $(MUT_DIR)/
	find $(MUT_DIR) -name __pycache__ -prune -exec rm -rf {} +
	$(BIN)/python tests/mutation_report.py restrict $(MUT_DIR)/pyproject.toml $(MODULE)
	cd $(MUT_DIR) && for m in $(MODULE); do \
	  case $$m in safety) p="$(MUT_safety)";; impedance) p="$(MUT_impedance)";; \
	    mpc) p="$(MUT_mpc)";; observer) p="$(MUT_observer)";; friction) p="$(MUT_friction)";; \
	    promp) p="$(MUT_promp)";; *) echo "unknown MODULE $$m"; exit 2;; esac; \
	  echo "== mutation: $$m"; \
	  eval nice $(CURDIR)/$(BIN)/mutmut run --max-children $(MUT_JOBS) $$p > mutmut_$$m.log 2>&1 \
	    || { tail -40 mutmut_$$m.log; exit 1; }; \
	  echo "$$m $$p" >> modules.txt; \
	done
	cd $(MUT_DIR) && $(CURDIR)/$(BIN)/python $(CURDIR)/tests/mutation_report.py modules.txt

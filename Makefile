# redlight: every target sets up .venv itself. `make help` lists them.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
# Installed first, and only when the venv has no torch at all: a CPU build that keeps CI fast. Users with
# their own CUDA torch in the venv are left alone; override with e.g. `make install TORCH_SPEC=torch==2.6.0`.
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
RUNS ?= runs
PARALLEL ?= 1
SWEEP_ARGS ?=
# Test scenarios each sweep-2x2 run drives in closed loop after its test (both modes; see the README).
CLOSED_LOOP ?= 100
# Seeds of sweep-2x2 (comma-separated): one seed by default; `make sweep-2x2 SEEDS=0,1,2,3,4` runs and reports five,
# with the paired verdicts of the report's first section (the README says how many seeds each headline needs).
SEEDS ?=
# DAgger rounds of sweep-dagger (redlight dagger's other defaults: 100 train scenarios and 200 steps a round).
DAGGER_ROUNDS ?= 2
# 1: sweep-dagger also runs DAgger's control, the same fine-tuning without its frames (<condition>_finetune runs),
# so the report tells DAgger's frames from its extra training (about 3 min more per run on 2 cores); 0: DAgger only.
DAGGER_CONTROL ?= 1

.DEFAULT_GOAL := help
.PHONY: help install install-123d test docs screenshot lint bench data sweep-2x2 sweep-recovery sweep-dagger sweep-4x4 sweep-w-max sweep-triggers sweep-aux-lambda \
        sweep-rule-tokens sweep-data-scaling sweep-weighters sweep-decoder report clean

# The variables a target's help text may name as $(NAME): `make help` shows their values.
HELP_VARIABLES := DAGGER_ROUNDS DAGGER_CONTROL CLOSED_LOOP SEEDS PARALLEL RUNS TORCH_SPEC

help: ## list the targets
	@grep -E '^[a-zA-Z0-9_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  %-20s %s\n", $$1, $$2}' \
	    | sed $(foreach v,$(HELP_VARIABLES),-e 's|$$($(v))|$(or $($(v)),(unset))|g')

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml | $(BIN)/activate
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $@

install: $(VENV)/.installed ## create .venv and install redlight with its dev tools

# py123d (the optional extra for real camera logs) is heavy; only the tests and the 123D verbs need it.
$(VENV)/.installed-123d: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e ".[dev,123d]"
	touch $@

install-123d: $(VENV)/.installed-123d ## also install the 123d extra (py123d: convert-123d, export-123d)

test: install-123d ## run the test suite (CPU only; DDP tests use 2 gloo processes), then build the docs with --strict
	$(BIN)/python -m pytest -q
	$(BIN)/mkdocs build --strict --quiet --site-dir "$$(mktemp -d)"

screenshot: install ## the README's picture: the main job's report in headless Chromium (docs/report-first-screen.png)
	$(BIN)/python docs/browser.py runs/2x2/report/report.html docs/report-first-screen.png

docs: install ## build the docs site into site/ (mkdocs; `.venv/bin/mkdocs serve` to browse it)
	$(BIN)/mkdocs build --strict

lint: install ## ruff
	$(BIN)/ruff check redlight tests benchmarks

$(VENV)/.installed-bench: $(VENV)/.installed-123d
	$(BIN)/python -m pip install --quiet -e ".[dev,123d,bench]"
	touch $@

bench: $(VENV)/.installed-bench ## ratio benchmarks (numbers go to benchmarks/results/)
	$(BIN)/python benchmarks/run_all.py

data: install ## generate (or reuse) the default synthetic dataset that training uses, and print its statistics
	$(BIN)/redlight data stats $$($(BIN)/python -c "from redlight.data.datamodule import SyntheticDataModule as S; \
	    d = S(); d.prepare_data(); print(d.dataset_path())")

sweep-2x2: install ## the main job: Baseline, BR, AUX, Full and the bounds on the tiny CPU model, closed loop, then the report
	$(BIN)/redlight sweep sweeps/2x2.yaml --runs $(RUNS) --parallel $(PARALLEL) --closed-loop $(CLOSED_LOOP) \
	    $(if $(SEEDS),--seeds $(SEEDS)) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/2x2 --print

sweep-recovery: install ## the 2x2 and its bounds trained with recovery frames, into runs/2x2 beside them; then the report
	$(BIN)/redlight sweep sweeps/recovery.yaml --runs $(RUNS) --parallel $(PARALLEL) --closed-loop $(CLOSED_LOOP) \
	    $(if $(SEEDS),--seeds $(SEEDS)) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/2x2 --print

sweep-dagger: install ## the 2x2 (fitted if missing), then $(DAGGER_ROUNDS) DAgger rounds per run as <condition>_dagger runs and their fine-tune-only controls; the report
	$(BIN)/redlight sweep sweeps/2x2.yaml --runs $(RUNS) --parallel $(PARALLEL) --closed-loop $(CLOSED_LOOP) \
	    --dagger $(DAGGER_ROUNDS) $(if $(filter-out 0,$(DAGGER_CONTROL)),--dagger-control) $(if $(SEEDS),--seeds $(SEEDS)) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/2x2 --print

sweep-4x4: install ## reweighting {off, DCCL, ACCL, both} x aux {off, TL, SL, both}
	$(BIN)/redlight sweep sweeps/toggles_4x4.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/toggles_4x4

sweep-w-max: install ## Full at w_max 1, 3, 5, 10, 15, 25
	$(BIN)/redlight sweep sweeps/w_max.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/w_max

sweep-triggers: install ## trigger-threshold variants
	$(BIN)/redlight sweep sweeps/triggers.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/triggers

sweep-aux-lambda: install ## aux loss coefficients
	$(BIN)/redlight sweep sweeps/aux_lambda.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/aux_lambda

sweep-rule-tokens: install ## n_tl, n_sl in {1, 2, 4}
	$(BIN)/redlight sweep sweeps/rule_tokens.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/rule_tokens

sweep-data-scaling: install ## Full at train_fraction 0.25..1.0 plus Baseline at 1.0
	$(BIN)/redlight sweep sweeps/data_scaling.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/data_scaling

sweep-weighters: install ## BR weighters {dccl+accl, +rule, +lateral, all four} x aux {off, on}
	$(BIN)/redlight sweep sweeps/weighters.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/weighters --print

sweep-decoder: install ## decoder training {teacher_forcing, noisy_teacher, rollout, context_only} x output x {Baseline, AUX}
	$(BIN)/redlight sweep sweeps/decoder.yaml --runs $(RUNS) --parallel $(PARALLEL) $(SWEEP_ARGS)
	$(BIN)/redlight report $(RUNS)/decoder --print

clean: ## remove runs and caches (keeps .venv and data)
	rm -rf $(RUNS) .pytest_cache .ruff_cache

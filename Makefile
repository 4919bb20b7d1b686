# Each target is the only command a fresh machine needs: it makes .venv if missing,
# installs zenform into it (editable, with the test extras), then does its job.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test typecheck lint sweep sweeps scale bench notebook view clean

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/zenform launch experiments/configs/paper_fig2.toml --set 'run.mode="async"' --out runs/paper-fig2
	$(BIN)/zenform report runs/paper-fig2

test: $(STAMP) typecheck
	command -v chromium >/dev/null || (apt-get update && apt-get install -y chromium)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# mypy, strict (pyproject.toml), on the package under its name: mypy does not follow the
# editable install's import hook, so it reads the checkout through a link named zenform.
TYPECHECK := $(VENV)/typecheck
typecheck: $(STAMP)
	mkdir -p $(TYPECHECK) && ln -sfn $(CURDIR) $(TYPECHECK)/zenform
	cd $(TYPECHECK) && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml \
		-m zenform -p zenform.agents -p zenform.world -p zenform.transport -p zenform.experiments

# The analysis notebook in JupyterLab (the `notebook` extra) on a run: make notebook RUN=runs/x
RUN ?= runs/paper-fig2
NOTEBOOK_STAMP := $(VENV)/.notebook
$(NOTEBOOK_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,notebook]'
	touch $(NOTEBOOK_STAMP)

notebook: $(NOTEBOOK_STAMP)
	@test -d $(RUN) || (echo "make notebook: $(RUN): no such run directory (make demo makes runs/paper-fig2)"; exit 2)
	ZENFORM_RUN=$(RUN) ZENFORM_SWEEP=$(SWEEP) $(BIN)/jupyter lab experiments/analysis.ipynb $(if $(filter 0,$(shell id -u)),--allow-root)

# Watch a run in the browser: make view RUN=runs/x (the address is printed)
view: $(STAMP)
	$(BIN)/zenform view $(RUN)

sweep: $(STAMP)
	$(BIN)/python -m zenform.experiments.sweep.formation --cases 200

sweeps: $(STAMP)
	for f in $(filter-out experiments/sweeps/scale-%,$(wildcard experiments/sweeps/*.toml)); do $(BIN)/zenform sweep $$f --out runs/sweeps/$$(basename $$f .toml) || exit 1; done

# The law at swarm scale (docs/scaling.md): days of CPU at n = 1000; resumable, cheap cells first
SCALE_SWEEPS := paper square-paper robust loss-robust loss-paper fold fold-average loss-fold paper-n1000 robust-n1000 loss-robust-n1000 loss-paper-n1000 fold-n1000
scale: $(STAMP)
	for s in $(SCALE_SWEEPS); do nice -n 19 $(BIN)/zenform sweep experiments/sweeps/scale-$$s.toml --out runs/scale/scale-$$s || exit 1; done
	$(BIN)/python -m zenform.experiments.analysis.scaling runs/scale/scale-* --md runs/scale/tables.md --figures docs/figures

bench: $(STAMP)
	$(BIN)/python experiments/bench/engine.py
	$(BIN)/python experiments/bench/sim_scaling.py
	$(BIN)/python experiments/bench/eventsim.py
	$(BIN)/python experiments/bench/lockstep.py
	$(BIN)/python experiments/bench/relay.py
	$(BIN)/python experiments/bench/scale.py
	$(BIN)/python experiments/bench/view.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache

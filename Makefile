# Two commands: `make demo` (set up, simulate the default dataset, run the pipeline) and `make test`.
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test bench setup clean

$(STAMP): pyproject.toml scripts/bootstrap.sh
	@bash scripts/bootstrap.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tfvpr-pipeline demo

# two pytest workers on two cores (at most four on larger machines): the end-to-end tests leave a core idle alone
test: $(STAMP)
	$(VENV)/bin/python -m pytest -n auto --maxprocesses 4 --dist worksteal

bench: $(STAMP)
	$(VENV)/bin/python bench/run_all.py

clean:
	rm -rf runs

# Two commands: `make demo` (main job on the bundled sample) and `make test`.
VENV ?= .venv
BIN = $(VENV)/bin
OUT ?= out/demo

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

demo: setup
	VENV=$(VENV) OUT=$(OUT) bash scripts/demo.sh

test: setup
	$(BIN)/python -m pytest -q tests; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; rc=0; fi; exit $$rc

bench: setup
	$(BIN)/python bench/fuse.py
	$(BIN)/python bench/calibrate.py

clean:
	rm -rf out .pytest_cache

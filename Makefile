# Two entry points for a fresh clone: `make demo` (set up, then a short BMIL run) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: a CPU build from the local disk (an unpinned torch pulls a multi-GB CUDA build)
	$(BIN)/python -m pip install -q -c constraints.txt torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/bmil train --algo bmil --task InvertedPendulum-P --seed 0 --timesteps 100000 --out runs/demo/bmil-InvertedPendulum-P --eval-episodes 10 --resume

test: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) runs/demo

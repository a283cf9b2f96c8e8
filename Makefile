# Two commands after clone: `make demo` and `make test`. Both build .venv first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv proto clean

venv: $(STAMP)

# torch is installed first and pinned (see docs/DEVELOPING.md): anything that depends on it
# must find 2.13.0 already there, or pip pulls a CUDA build.
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip==26.3.1 setuptools==84.2.1
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[server,dev,milvus]'
	touch $(STAMP)

proto: $(STAMP)
	$(BIN)/python scripts/gen_proto.py

demo: $(STAMP)
	$(BIN)/python -m sgalign_server.demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info

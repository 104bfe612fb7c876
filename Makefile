# t2mem — developer entry points. Every target creates .venv on first use.
PY        ?= python3
VENV      := .venv
BIN       := $(VENV)/bin
PYTHON    := $(BIN)/python
STAMP     := $(VENV)/.installed
export MUJOCO_GL ?= egl
export OMP_NUM_THREADS ?= 2

.PHONY: setup demo test lint protos bench-memory bench-policy bench-tasks bench-sessions bench-server bench-profile bench-load clean

$(STAMP): pyproject.toml
	test -x $(PYTHON) || $(PY) -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --upgrade pip
	# torch first: the CPU build from local disk, which the project's torch range accepts.
	$(PYTHON) -m pip install --quiet torch==2.13.0
	$(PYTHON) -m pip install --quiet -e '.[server,sim,dev]'
	touch $(STAMP)

setup: $(STAMP)

# A local t2mem-serve on the bundled checkpoint (free ports), 3 VideoUnmask episodes, then stop.
demo: $(STAMP)
	$(BIN)/t2mem-rollout --task VideoUnmask --difficulty easy --episodes 3 --video out/demo.gif

# Tests run torch single-threaded: results do not depend on it, and a shared machine's other
# processes cannot stall a two-thread barrier.
test: $(STAMP)
	$(BIN)/ruff check .
	OMP_NUM_THREADS=1 $(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench-memory: $(STAMP)
	$(PYTHON) -m t2mem.bench_memory

bench-policy: $(STAMP)
	$(PYTHON) -m t2mem.bench_policy

bench-tasks: $(STAMP)
	$(PYTHON) -m client.tasks.bench

bench-sessions: $(STAMP)
	$(PYTHON) -m sessions.bench

bench-server: $(STAMP)
	$(PYTHON) -m server.bench

# The paper's latency comparison in process (small scale on a CPU), then a concurrency sweep
# against a local tiny t2mem-serve; both write their tables and figures under out/.
bench-profile: $(STAMP)
	$(PYTHON) loadtest/profile.py

bench-load: $(STAMP)
	$(PYTHON) loadtest/load.py

# Regenerate protos/t2mem_pb2{,_grpc}.py and .pyi (commit them; tests/protos checks they are current).
# The proto is compiled from the repo root, so the generated grpc module imports `protos.t2mem_pb2`.
protos: $(STAMP)
	$(PYTHON) -m grpc_tools.protoc -I . --python_out=. --grpc_python_out=. --pyi_out=. protos/t2mem.proto

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache

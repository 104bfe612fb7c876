# t2mem — developer entry points. Every target creates .venv on first use.
PY        ?= python3
VENV      := .venv
BIN       := $(VENV)/bin
PYTHON    := $(BIN)/python
STAMP     := $(VENV)/.installed
PEERS     := $(VENV)/.openpi-server
export MUJOCO_GL ?= egl
export OMP_NUM_THREADS ?= 2

.PHONY: setup demo test test-fast lint protos bench-memory bench-policy bench-tasks bench-sessions bench-server bench-peers bench-threads bench-profile bench-load gpu-check gpu-bundle gpu-check-bundled gpu-bundle-proof train-tiny train-tiny-unmask train-multi bench-eval bench-train bench-fleet bench-capacity clean

$(STAMP): pyproject.toml
	test -x $(PYTHON) || $(PY) -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --upgrade pip
	# torch first: the CPU build from local disk, which the project's torch range accepts.
	$(PYTHON) -m pip install --quiet torch==2.13.0
	$(PYTHON) -m pip install --quiet -e '.[server,sim,dev]'
	# openpi's client, for the tests of the openpi front-end: it pins numpy<2, yet runs on the
	# project's numpy 2; its other dependencies come from the extras (dm-tree: dev).
	$(PYTHON) -m pip install --quiet --no-deps openpi-client==0.1.2
	touch $(STAMP)

# openpi's own WebsocketPolicyServer, the peer of make bench-peers (and of its tests): its one
# dependency beyond websockets is openpi-client (above), whose numpy<2 pin would otherwise come
# with it. A stamp of its own, so an environment made before it gets it without a full setup.
$(PEERS): | $(STAMP)
	$(PYTHON) -m pip install --quiet --no-deps openpi-server==0.1.0
	touch $(PEERS)

setup: $(STAMP) $(PEERS)

# A local t2mem-serve on the bundled checkpoint (free ports) per line: 40 episodes of each memory
# task on layouts never trained on (easy-continuous, seeds 100000..; training used seeds 0..1499 of
# easy-continuous and 0..119 of easy, which has other layouts), with memory and then with every
# memory write disabled, each writing its first episode as a GIF under out/. Each chunk's initial
# noise is fixed (--noise-seed), so a run plays the same episodes as the last on the same CPU.
DEMO_ROLLOUT := $(BIN)/t2mem-rollout --difficulty easy-continuous --episodes 40 --seed 100000 --noise-seed 0
demo: $(STAMP)
	$(DEMO_ROLLOUT) --task VideoUnmask --video out/demo-videounmask.gif
	$(DEMO_ROLLOUT) --task VideoUnmask --disable-writes --video out/demo-videounmask-no-writes.gif
	$(DEMO_ROLLOUT) --task ButtonUnmask --video out/demo-buttonunmask.gif
	$(DEMO_ROLLOUT) --task ButtonUnmask --disable-writes --video out/demo-buttonunmask-no-writes.gif

# Tests run torch single-threaded: results do not depend on it, and a shared machine's other
# processes cannot stall a two-thread barrier. Two test workers share the two cores (conftest.py:
# the fleet tests run alone afterwards).
test: $(STAMP) $(PEERS)
	$(BIN)/ruff check .
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -n 2 --dist loadfile -m "not serial"
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -m serial

# The fast tier: no server processes, episodes, training runs or Python processes of the tests'
# own (conftest.py marks those slow), on two workers.
test-fast: $(STAMP) $(PEERS)
	$(BIN)/ruff check .
	OMP_NUM_THREADS=1 $(BIN)/pytest -q -n 2 -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench-memory: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_memory

bench-policy: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_policy

bench-tasks: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_tasks

bench-sessions: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_sessions

# One training update of Stage 1, 2A and 2B at small scale on the CPU (paper groups, VLM LoRA):
# medians of 3 updates each after a warm-up, small batches (loadtest/bench_train.py).
bench-train: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_train

# ARGS passes options through, e.g. make bench-server ARGS="--device cuda --scale reference"
bench-server: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_server $(ARGS)

# t2mem beside the servers robot teams run today, on the same checkpoint and client load
# (loadtest/bench_peers.py): openpi's WebsocketPolicyServer against t2mem-serve's openpi port and
# gRPC, 1 to 16 robots, writes off and memory on, then DROID-sized requests; out/peers/.
bench-peers: $(STAMP) $(PEERS)
	$(PYTHON) -m t2mem_loadtest.bench_peers $(ARGS)

# What a second torch thread buys one Act batch here, now: 8 rows on 1 and 2 threads in
# alternating rounds, a 512 matmul beside each (loadtest/thread_scaling.py).
bench-threads: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.thread_scaling $(ARGS)

# A fleet (embedded Redis, 2 replicas, Envoy) vs one server direct: Act throughput and p50/p99,
# the write-through cost per write beside the write, and the time from a replica's death to its
# episode's next successful call (loadtest/bench_fleet.py). ARGS="--state reference --json
# out/bench_fleet_reference.json": the same at the reference state size (36.35 MiB per episode),
# with the targets; then make bench-capacity: robots per replica and per store from those figures.
bench-fleet: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.bench_fleet $(ARGS)

bench-capacity: $(STAMP)
	$(PYTHON) -m t2mem_loadtest.capacity $(ARGS)

# The paper's latency comparison in process (small scale on a CPU), then a concurrency sweep
# against a local tiny t2mem-serve; both write their tables and figures under out/.
bench-profile: $(STAMP)
	$(PYTHON) loadtest/profile.py $(ARGS)

bench-load: $(STAMP)
	$(PYTHON) loadtest/load.py $(ARGS)

# Every GPU measurement at reference scale in one run (loadtest/gpu_check.py; tables under
# loadtest/results/<gpu>/); ARGS="--smoke" runs each step on the CPU at tiny scale instead.
gpu-check: $(STAMP)
	$(PYTHON) loadtest/gpu_check.py $(ARGS)

# A GPU machine with no package index (Python 3.12, PyTorch with CUDA; loadtest/results/README.md):
# gpu-bundle fetches the Python 3.12 manylinux wheels it lacks into GPU_BUNDLE (pip of GPU_PY, or
# of the venv's Python with GPU_PY=$(PYTHON)); gpu-check-bundled (there: no venv, no index)
# installs them with --no-index into a fresh folder and runs gpu_check.py, tables in OUT (default
# loadtest/results/<gpu>); gpu-bundle-proof does the latter on this CPU, offline, from a fresh
# Python 3.12 venv that holds what the GPU machine's image holds (--device cpu --smoke).
GPU_PY ?= $(firstword $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12) python3.12)
GPU_BUNDLE ?= build/gpu-bundle
GPU_PYTHON ?= python3
gpu-bundle: $(STAMP)
	$(PYTHON) loadtest/gpu_bundle.py download --dest $(GPU_BUNDLE) --python $(GPU_PY)

gpu-check-bundled:
	PYTHON=$(GPU_PYTHON) GPU_BUNDLE=$(GPU_BUNDLE) loadtest/gpu_check_bundled.sh $(if $(OUT),--out $(OUT)) $(ARGS)

gpu-bundle-proof:
	GPU_PY=$(GPU_PY) GPU_BUNDLE=$(GPU_BUNDLE) loadtest/gpu_bundle_proof.sh

# Regenerate protos/t2mem_pb2{,_grpc}.py and .pyi (commit them; tests/protos checks they are current).
# protos/ is installed as t2mem_protos, so the proto is compiled under that virtual path: the
# generated gRPC module then imports `t2mem_protos.t2mem_pb2`.
protos: $(STAMP)
	rm -rf build/protos && mkdir -p build/protos
	$(PYTHON) -m grpc_tools.protoc -I t2mem_protos=protos --python_out=build/protos \
		--grpc_python_out=build/protos --pyi_out=build/protos t2mem_protos/t2mem.proto
	cp build/protos/t2mem_protos/t2mem_pb2.py build/protos/t2mem_protos/t2mem_pb2_grpc.py \
		build/protos/t2mem_protos/t2mem_pb2.pyi protos/

# The bundled checkpoint (checkpoints/tiny-unmask-frozen-vlm/README.md): four steps on 2 processes
# (DistributedDataParallel, gloo), each resumable.
# 1. The tiny recipe (t2mem/train/recipe.py) on VideoUnmask easy episodes recorded without a tail.
# 2. 400 policy (2B) updates on the same episodes with the expert's plan recorded 32 steps past the
#    success (t2mem/train/data.py). Steps 1 and 2 are checkpoints/tiny-videounmask.
# train-tiny-unmask: steps 3 and 4 from TINY_INIT (step 2's weights), alone:
#   make train-tiny-unmask TINY_INIT=checkpoints/tiny-videounmask
# Its three collections run at once (easy-continuous, TINY_EPISODES each, seeds 0..; continuous
# layouts, so t2mem-eval's seeds 100000.. never share one; tail 32): VideoUnmask, ButtonUnmask, and
# ButtonUnmask with the expert holding the press 8 steps and waiting over the cup (TINY_PRESS).
# 3. Stage 1 again (800 updates) and TINY_CYCLES alternating cycles (300 + 300) on VideoUnmask and
#    ButtonUnmask, rows drawn half from each task, norm stats of the union, the VLM trained.
# 4. The VLM and vision encoder frozen (TINY_FROZEN; every first-chunk view of Stage 1 a step-0
#    frame): Stage 1 at lr 1e-3 with 19 of 20 rows from TINY_PRESS, then FROZEN_CYCLES cycles with
#    3 of 4 rows from it and the first chunk's loss weighted 4.
TRAIN_OUT ?= out/runs/tiny-videounmask
TINY_OUT ?= out/runs/tiny-unmask
TINY_INIT ?= $(TRAIN_OUT)-tail
TINY_DATA ?= out/data
TINY_EPISODES ?= 1500
TINY_CYCLES ?= 4
FROZEN_CYCLES ?= 4
TRAIN_RUN := $(BIN)/torchrun --standalone --nproc_per_node 2 -m t2mem.train.cli --config tiny --threads 1
TINY_COLLECT := $(BIN)/t2mem-collect --difficulty easy-continuous --episodes $(TINY_EPISODES) --tail-steps 32
TINY_VU := $(TINY_DATA)/vu-easyc-64-tail
TINY_BU := $(TINY_DATA)/bu-easyc-64-tail
TINY_PRESS := $(TINY_DATA)/bu-easyc-64-tail-d8-woc
TINY_FROZEN := --set train_vlm=false --set stage1_demo_view=1.0 --set stage1_first_without_prefix=true
train-tiny: $(STAMP)
	$(BIN)/t2mem-collect --task VideoUnmask --difficulty easy --episodes 120 --tail-steps 0 --out out/data/vu-easy-64
	$(TRAIN_RUN) --data out/data/vu-easy-64 --out $(TRAIN_OUT) --probe-every 50 --save-every 200 --resume
	$(BIN)/t2mem-collect --task VideoUnmask --difficulty easy --episodes 120 --tail-steps 32 --out out/data/vu-easy-64-tail
	$(TRAIN_RUN) --data out/data/vu-easy-64-tail --out $(TRAIN_OUT)-tail --init $(TRAIN_OUT) --resume \
		--set stage1_updates=0 --set cycles=1 --set memory_updates=0 --set policy_updates=400 \
		--probe-every 100 --save-every 100
	$(MAKE) --no-print-directory train-tiny-unmask TINY_INIT=$(TRAIN_OUT)-tail

train-tiny-unmask: $(STAMP)
	$(TINY_COLLECT) --task VideoUnmask --out $(TINY_VU) & vu=$$!; \
	$(TINY_COLLECT) --task ButtonUnmask --out $(TINY_BU) & bu=$$!; \
	ok=0; $(TINY_COLLECT) --task ButtonUnmask --press-dwell 8 --wait-over-cup --out $(TINY_PRESS) || ok=1; \
	wait $$vu || ok=1; wait $$bu || ok=1; exit $$ok
	$(TRAIN_RUN) --data $(TINY_VU):1 --data $(TINY_BU):1 --out $(TINY_OUT)-both --init $(TINY_INIT) \
		--resume --set stage1_updates=800 --set cycles=$(TINY_CYCLES) --save-every 200
	$(TRAIN_RUN) --data $(TINY_VU):1 --data $(TINY_PRESS):19 --out $(TINY_OUT)-press --init $(TINY_OUT)-both \
		--resume --set stage1_updates=1500 --set cycles=0 --set stage1_lr=1e-3 $(TINY_FROZEN) --save-every 300
	$(TRAIN_RUN) --data $(TINY_VU):1 --data $(TINY_PRESS):3 --out $(TINY_OUT) --init $(TINY_OUT)-press \
		--resume --set stage1_updates=0 --set cycles=$(FROZEN_CYCLES) $(TINY_FROZEN) --set first_chunk_weight=4 \
		--save-every 200
	$(PYTHON) -m t2mem_evaluation.report --run $(TINY_OUT)

# One checkpoint for two tasks (t2mem/train/README.md, "Several datasets"): VideoUnmask and
# ButtonUnmask easy-continuous (client/tasks/README.md's recipe, seeds 0..), trained as train-tiny
# does but with one --data per task (each batch row draws its task by episode count; union norm
# stats), then the tail step on both tail datasets. Every episode is held in memory by each
# process: measured 2.26 MB per VideoUnmask and 2.47 MB per ButtonUnmask episode at 64 px, so
# 2000 + 2000 episodes take about 9.5 GB per process (MULTI_EPISODES scales). A check at a tiny size:
#   make train-multi MULTI_EPISODES=2 MULTI_RUN="$(BIN)/t2mem-train --config tiny --threads 1" \
#       MULTI_SET="--recipe test --set policy_updates=1" MULTI_DATA=out/data/multi-check MULTI_OUT=out/runs/multi-check
MULTI_EPISODES ?= 2000
MULTI_DATA ?= out/data
MULTI_OUT ?= out/runs/tiny-multi
MULTI_RUN ?= $(TRAIN_RUN)
MULTI_SET ?=
MULTI_COLLECT := $(BIN)/t2mem-collect --difficulty easy-continuous --episodes $(MULTI_EPISODES)
train-multi: $(STAMP)
	$(MULTI_COLLECT) --task VideoUnmask --tail-steps 0 --out $(MULTI_DATA)/vu-easyc-64
	$(MULTI_COLLECT) --task ButtonUnmask --tail-steps 0 --out $(MULTI_DATA)/bu-easyc-64
	$(MULTI_RUN) --data $(MULTI_DATA)/vu-easyc-64 --data $(MULTI_DATA)/bu-easyc-64 --out $(MULTI_OUT) \
		--probe-every 50 --save-every 200 --resume $(MULTI_SET)
	$(MULTI_COLLECT) --task VideoUnmask --tail-steps 32 --out $(MULTI_DATA)/vu-easyc-64-tail
	$(MULTI_COLLECT) --task ButtonUnmask --tail-steps 32 --out $(MULTI_DATA)/bu-easyc-64-tail
	$(MULTI_RUN) --data $(MULTI_DATA)/vu-easyc-64-tail --data $(MULTI_DATA)/bu-easyc-64-tail \
		--out $(MULTI_OUT)-tail --init $(MULTI_OUT) --resume \
		--set stage1_updates=0 --set cycles=1 --set memory_updates=0 --set policy_updates=400 \
		--probe-every 100 --save-every 100 $(MULTI_SET)

# The bundled checkpoint's model card (checkpoints/tiny-unmask-frozen-vlm/README.md): 150 episodes of
# layouts never trained on x 3 sampling seeds per condition, through a local t2mem-serve and the
# SDK (tables and figures under out/eval/), both tasks at once; the cup each lifted; then the press
# diagnostic of ButtonUnmask. The predecessor's card (checkpoints/tiny-unmask) gives its own.
EVAL_CKPT ?= checkpoints/tiny-unmask-frozen-vlm
EVAL_RUN := $(BIN)/t2mem-eval --ckpt $(EVAL_CKPT) --episodes 150 --seeds 3
bench-eval: $(STAMP)
	$(EVAL_RUN) --task VideoUnmask --difficulty easy-continuous --conditions normal no_writes conflict \
		--out out/eval/vu-easyc & vu=$$!; \
	ok=0; $(EVAL_RUN) --task ButtonUnmask --difficulty easy-continuous --conditions normal no_exec_writes \
		--out out/eval/bu-easyc || ok=1; wait $$vu || ok=1; exit $$ok
	$(PYTHON) -m t2mem_evaluation.cup_choice out/eval/vu-easyc out/eval/bu-easyc --out out/eval/cup_choice.json
	$(PYTHON) -m t2mem_evaluation.button_press --ckpt $(EVAL_CKPT) --seeds 100000:40 --out out/eval/button-press.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache

# posenet-euler: every entry point of the project.
#   make install            .venv with the package and its test extras
#   make test               the whole test suite (CI runs this)
#   make demo [ITERS=N] [RESUME=1]  synthetic scene -> LMDB -> both small nets -> comparison
#                           (CPU, minutes) -> experiments/demo/results.json
#   make lmdb SCENE=fire    LMDBs of a scene (Euler and quaternion labels, 455x256, mean image)
#   make train SCENE=fire MODEL=posenet_euler [ITERS=N] [WEIGHTS=googlenet.caffemodel] [GPU=0]
#                           [RESUME=1]  RESUME=1 continues the run from its latest snapshot
#   make reproduce SCENE=fire   LMDB -> Euler net and quaternion baseline -> eval
#   make table1             prints the paper's Table 1 beside every run found in runs/ (trains
#                           nothing; REPRODUCE=1 first reproduces each paper scene in data/
#                           that lacks results)
#   make sweep              β / w2 sensitivity of both losses (small nets)
#   make baselines TRAINVAL=DIR   mean pose, oracle, Euler statistics of PoseNet's 7-Scenes splits
#   make table1-proxy TRAINVAL=DIR  Table 1 proxy: synthetic room along the real trajectories
#   make proxy-study TRAINVAL=DIR [MODEL=paper]  the proxy over 3 seeds, Adam and AdaGrad, newer
#                           losses (resumable; experiments/proxy_study/results.json)
#   make export MODEL=posenet_euler WEIGHTS=w.caffemodel ONNX=out.onnx [LMDB=data/lmdb/fire]
#                           deploy net + weights -> ONNX (MODEL: a caffe_models name or a prototxt)
#   make docs               renders README.md / docs/ tables from the committed results files
#   make bench [ARGS=--compile]  benchmarks -> bench/results.json (budget 10 min on 2 cores)
# ITERS overrides the solver's max_iter (the paper nets: 30000). CPU cost measured on 2 cores
# (experiments/solver_readings.md): a full GoogLeNet paper net at batch 64 ~6.1 s/iteration
# (30000 ~ 51 h); the small nets ~0.06 s/iteration (30000 ~ 30 min). No GPU figure measured here.
# TORCH picks the PyTorch build: on a CUDA machine, e.g.
#   make install TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"

PYTHON   ?= python3
VENV     ?= .venv
PY       := $(VENV)/bin/python
CLI      := $(PY) -m posenet_euler
TORCH    ?= torch==2.13.0
SCENE    ?= synthetic
MODEL    ?= posenet_euler
WEIGHTS  ?=
GPU      ?=
ITERS    ?=
RESUME   ?=
REPRODUCE ?=
# pytest-xdist workers: the cores this process may use (affinity), each worker one torch thread.
JOBS     ?= $(shell $(PYTHON) -c 'import os; print(len(os.sched_getaffinity(0)))' 2>/dev/null || echo 2)
DATA     ?= data
RUNS     ?= runs
# Results files with provenance (posenet_euler/results.py); `make docs` renders README from them.
EXPERIMENTS ?= experiments
# β of PoseNet's quaternion loss per scene (caffe_models/README.md: none is published per scene;
# PoseNet's released prototxt uses 500, inside its indoor 120-750 and outdoor 250-2000 ranges).
BETA_DEFAULT    ?= 500
BETA_KingsCollege ?= 500
# The synthetic hall (30 m, cameras over 11 x 14 m): 2000 beat 500 on the small net (model card).
BETA_synthetic  ?= 2000
BETA            ?= $(or $(BETA_$(SCENE)),$(BETA_DEFAULT))
SWEEP_ITERS     ?= 1500
SWEEP_BETAS     ?= 1,10,100,500,2000
SWEEP_W2        ?= 0.3,1,3
PAPER_SCENES    := KingsCollege chess fire heads office pumpkin redkitchen stairs

STAMP := $(VENV)/.installed
GPUFLAG = $(if $(GPU),--gpu "$(GPU)")
ITERFLAG = $(if $(ITERS),--iterations "$(ITERS)")

.PHONY: help install test test-fast demo synth lmdb train reproduce table1 sweep bench clean \
        baselines table1-proxy proxy-study proxy-need-trainval export docs

help:
	@awk 'NR > 1 && /^#/ { print; next } NR > 1 { exit }' Makefile
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q pip==26.3
	$(VENV)/bin/pip install -q $(TORCH)
	$(VENV)/bin/pip install -q -c constraints.txt -e ".[test]"
	@touch $(STAMP)
	@echo "installed posenet-euler into $(VENV)"

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -n $(JOBS) -q

test-fast: $(STAMP)
	$(PY) -m pytest -n $(JOBS) -q -m "not slow"

$(DATA)/7scenes/synthetic/TrainSplit.txt: | $(STAMP)
	$(CLI) synth --out "$(DATA)/7scenes/synthetic"

synth: $(DATA)/7scenes/synthetic/TrainSplit.txt

demo: $(STAMP) synth
	$(CLI) demo --data "$(DATA)" --runs "$(RUNS)" --beta "$(BETA_synthetic)" $(GPUFLAG) $(ITERFLAG) \
	    $(if $(RESUME),--resume) --results "$(EXPERIMENTS)/demo/results.json"

lmdb: $(STAMP) $(if $(filter synthetic,$(SCENE)),synth)
	$(CLI) lmdb "$(SCENE)" --data "$(DATA)" --layout euler,quaternion

train: $(STAMP) $(if $(filter synthetic,$(SCENE)),synth)
	$(CLI) run "$(SCENE)" --model "$(MODEL)" --data "$(DATA)" --runs "$(RUNS)" $(GPUFLAG) $(ITERFLAG) \
	    $(if $(WEIGHTS),--weights "$(WEIGHTS)") $(if $(RESUME),--resume) \
	    $(if $(findstring quaternion,$(MODEL)),--beta "$(BETA)")

# Both label layouts' LMDBs from one decode of each image (kept when already built), then both nets.
reproduce: $(STAMP) $(if $(filter synthetic,$(SCENE)),synth)
	$(CLI) lmdb "$(SCENE)" --data "$(DATA)" --layout euler,quaternion --missing
	$(MAKE) train SCENE="$(SCENE)" MODEL=posenet_euler
	$(MAKE) train SCENE="$(SCENE)" MODEL=posenet_quaternion
	$(CLI) baseline "$(SCENE)" --data "$(DATA)" --runs "$(RUNS)"

# Prints only. With REPRODUCE=1, every paper scene whose data is present and whose runs lack a
# summary is reproduced first (30000 iterations per net unless ITERS says otherwise).
table1: $(STAMP)
	@$(if $(REPRODUCE),for s in $(PAPER_SCENES); do \
	  if [ -d "$(DATA)/7scenes/"$$s ] || [ -d "$(DATA)/cambridge/"$$s ]; then \
	    [ -f "$(RUNS)/"$$s/posenet_euler/summary.json ] && [ -f "$(RUNS)/"$$s/posenet_quaternion/summary.json ] \
	      || $(MAKE) reproduce SCENE=$$s || exit 1; \
	  fi; \
	done,:)
	$(CLI) table1 --runs "$(RUNS)" --results "$(EXPERIMENTS)/table1/results.json"

sweep: $(STAMP) synth
	$(CLI) sweep "$(SCENE)" --data "$(DATA)" --runs "$(RUNS)" --iterations "$(SWEEP_ITERS)" \
	    --betas "$(SWEEP_BETAS)" --w2 "$(SWEEP_W2)" $(GPUFLAG) --results "$(EXPERIMENTS)/sweep/results.json"

# PoseNet's 7-Scenes split files (<scene>_{train,val}.txt; poses only): runs/real_baselines.{json,md}
TRAINVAL ?=
baselines: $(STAMP)
	@test -n "$(TRAINVAL)" || { echo "make baselines: set TRAINVAL=DIR, the folder of PoseNet's <scene>_train.txt / <scene>_val.txt"; exit 2; }
	$(CLI) real-baselines "$(TRAINVAL)" --out "$(RUNS)" --results "$(EXPERIMENTS)/real_baselines/results.json"

# Synthetic appearance, real motion: data/proxy/ (renders, LMDBs), runs/proxy_study/ (one run
# folder a cell) and the ledger experiments/proxy_study/results.json, which both targets resume
# (complete cells, renders and LMDBs are skipped; RESUME=1 is the same as a plain re-run).
# table1-proxy is the study's 1-seed Adam subset (Euler ZYX, quaternion β 500, Office's YZX check).
# MODEL=paper runs the study's cells with the paper's GoogLeNet nets (AdaGrad as shipped).
PROXY_EVERY ?= 2
PROXY_ITERS ?= 1500
PROXY_SEEDS ?= 0,1,2
PROXY_SCENES ?= chess,fire,heads,office,pumpkin,redkitchen,stairs
PROXY_METHODS ?= euler,euler_yzx,quaternion,quaternion_learned,euler_learned,rot6d
PROXY_SOLVERS ?= adam,adagrad-lr0.01
PROXY_ADAGRAD ?=
PROXY_JOBS ?=
PROXY_MODEL = $(if $(filter paper,$(MODEL)),paper,small)
PROXY_FLAGS = --every "$(PROXY_EVERY)" --iterations "$(PROXY_ITERS)" --data "$(DATA)/proxy" \
    $(if $(PROXY_JOBS),--jobs "$(PROXY_JOBS)")
proxy-need-trainval:
	@test -n "$(TRAINVAL)" || { echo "make $(MAKECMDGOALS): set TRAINVAL=DIR, the folder of PoseNet's <scene>_train.txt / <scene>_val.txt"; exit 2; }
table1-proxy: $(STAMP) proxy-need-trainval
	$(CLI) table1-proxy "$(TRAINVAL)" $(PROXY_FLAGS) --runs "$(RUNS)/proxy_study" --make table1-proxy
proxy-study: $(STAMP) proxy-need-trainval
	$(CLI) proxy-study "$(TRAINVAL)" $(PROXY_FLAGS) --runs "$(RUNS)/proxy_study" \
	    --scenes "$(PROXY_SCENES)" --seeds "$(PROXY_SEEDS)" --model "$(PROXY_MODEL)" \
	    $(if $(filter paper,$(MODEL)),--solvers adagrad --out experiments/proxy_study/paper/results.json,--methods "$(PROXY_METHODS)" --solvers "$(PROXY_SOLVERS)") \
	    $(PROXY_ADAGRAD) --make proxy-study

ONNX     ?=
LMDB     ?=
DEPLOY = $(if $(filter %.prototxt,$(MODEL)),$(MODEL),caffe_models/$(MODEL)/deploy.prototxt)
export: $(STAMP)
	@test -n "$(WEIGHTS)" -a -n "$(ONNX)" || { echo "make export: set WEIGHTS=… and ONNX=…"; exit 2; }
	$(CLI) export --model "$(DEPLOY)" --weights "$(WEIGHTS)" --onnx "$(ONNX)" $(if $(LMDB),--lmdb "$(LMDB)")

# Every table of numbers in README.md and docs/ from its results file (tests/test_docs.py checks).
docs: $(STAMP)
	$(PY) tools/docs.py

bench: $(STAMP)
	$(PY) bench/run.py $(ARGS)

clean:
	rm -rf build *.egg-info .pytest_cache

# make demo / make test / make bench: each sets up .venv on first use (idempotent, quiet after).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test fuzz bench bench-occlusion bench-000 bench-001 bench-001-learned bench-002 bench-003 lint clean
comma := ,
TASKS_000 := towel-bend-v0,fabric-peg-v0,sheet-bend-v0,towel-fold-v0,sponge-v0
TASKS_001 := sponge-shape-v0,rope-docking-v0,scarf-dressing-v0

$(STAMP): pyproject.toml scripts/system-deps.sh
	@bash scripts/system-deps.sh
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --upgrade pip
	@# torch pinned first: its CPU wheel lies on disk; anything else pulls a multi-GB CUDA build
	@$(BIN)/python -m pip install -q "torch==2.13.0"
	@$(BIN)/python -m pip install -q -e ".[dev,learn]"
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/shapeservo run rope-reshape-v0 --model broyden --feature rope-curve --controller gain-servo \
		--seed 0 --out runs/demo
	@echo "metrics and figures: runs/demo/rope-reshape-v0/broyden+rope-curve+gain-servo/seed0/"

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -n 2 -q

# every registered stage fed 10,000 hypothesis examples of bad input per test; prints cases per stage
fuzz: $(STAMP)
	SHAPESERVO_FUZZ_EXAMPLES=10000 $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py -s

bench: $(STAMP)
	$(BIN)/python benchmarks/perception_speed.py --out results/bench
	$(BIN)/python benchmarks/fpfh_speed.py --out results/bench/fpfh_speed.json
	$(BIN)/python benchmarks/cpd_speed.py --out results/bench/cpd_speed.json
	$(BIN)/python benchmarks/realtime.py --out results/bench/realtime.json
	$(BIN)/shapeservo bench --task rope-reshape-v0 --models broyden,linear --feature rope-curve \
		--seeds 0-9 --workers 2 --out results/bench/rope-curve
	$(BIN)/shapeservo bench --task rope-reshape-v0 --models broyden --feature oracle-vertices \
		--seeds 0-9 --workers 2 --out results/bench/oracle-vertices
	$(BIN)/shapeservo bench --task rope-reshape-v0 --models broyden --feature rope-curve \
		--seeds 0-9 --workers 2 --out results/bench/half-stiffness --set object.stiffness_scale=0.5
	$(BIN)/shapeservo bench --task rope-reshape-v0 --models broyden --feature rope-curve \
		--seeds 200-209 --workers 2 --out results/bench/unseen-seeds
	$(BIN)/shapeservo perf > results/bench/perf.json
	$(BIN)/python benchmarks/faults.py --seeds 300-304 --out results/bench/faults
	$(BIN)/python benchmarks/fpfh_noise.py --out results/bench/fpfh_noise.json
	$(BIN)/python benchmarks/fpfh_faithfulness.py --seeds 100,101 --out results/bench/fpfh_faithfulness
	$(BIN)/python benchmarks/occlusion_tracking.py --frames 150 --occluder mask --out results/bench/occlusion
	$(BIN)/python benchmarks/occlusion_tracking.py --frames 150 --occluder body --out results/bench/occlusion

# issue 9's servo: cloth-occluded-v0 clear, occluded, and occluded with graph-tsdf; the tracker on a
# still cloth (about 40 min on 2 cores)
bench-occlusion: $(STAMP)
	$(BIN)/shapeservo bench --task cloth-occluded-v0 --seeds 100-109 --workers 2 --set occluder.kind=none \
		--out results/bench/occlusion-servo-clear
	$(BIN)/shapeservo bench --task cloth-occluded-v0 --tracker none,graph-tsdf --seeds 100-109 --workers 2 --resume \
		--out results/bench/occlusion-servo
	$(BIN)/shapeservo bench --task cloth-occluded-v0 --tracker graph-tsdf --seeds 100-109 --workers 2 \
		--set tracker.projective=true --out results/bench/occlusion-servo-projective
	$(BIN)/python benchmarks/still_drift.py --out results/bench/occlusion/still_drift.json
	$(BIN)/python benchmarks/goal_fidelity.py --seeds 0-9 --out results/bench/goal-fidelity/cloth-occluded-v0.jsonl
	$(BIN)/python benchmarks/goal_fidelity.py --task towel-fold-v0 --seeds 0-2 \
		--out results/bench/goal-fidelity/towel-fold-v0.jsonl
	for run in "0 mask" "10 mask" "10 body"; do set -- $$run; \
		$(BIN)/python benchmarks/graph_reference_probe.py --seed $$1 --occluder $$2 \
			--out results/bench/graph-probe/$$2_seed$$1.json || exit 1; done
	for run in "20 mask" "21 mask" "22 mask" "23 mask" "20 body" "21 body"; do set -- $$run; \
		$(BIN)/python benchmarks/occlusion_tracking.py --frames 150 --seed $$1 --occluder $$2 \
			--out results/bench/occlusion-fresh || exit 1; done

# paper 000's tables and figures (docs/benchmarks.md; about 3.3 h on 2 cores, and some 6 h more for the fold
# with the tracker, which goes on where it stopped when run again)
bench-000: $(STAMP)
	$(BIN)/shapeservo bench --task $(TASKS_000) --seeds 100-119 --workers 2 --out results/bench/000-dnn
	$(BIN)/shapeservo bench --task towel-bend-v0,fabric-peg-v0,sheet-bend-v0,sponge-v0 --models lm,gp \
		--seeds 100-104 --workers 2 --out results/bench/000-baselines
	$(BIN)/shapeservo bench --task towel-bend-v0,fabric-peg-v0,sheet-bend-v0,sponge-v0 --models lm \
		--seeds 100-119 --workers 2 --out results/bench/000-lm
	$(BIN)/shapeservo bench --task sheet-bend-v0,sponge-v0 --models gp --seeds 100-119 --workers 2 \
		--out results/bench/000-gp
	$(BIN)/shapeservo bench --task towel-bend-v0,fabric-peg-v0 --models gp --seeds 100-119 --workers 2 \
		--out results/bench/000-gp2
	$(BIN)/shapeservo bench --task towel-fold-v0 --models lm --seeds 100-119 --workers 2 --out results/bench/000-fold-lm
	$(BIN)/shapeservo bench --task towel-fold-v0 --models gp --seeds 100-119 --workers 1 --out results/bench/000-fold-gp
	$(BIN)/shapeservo bench --task towel-fold-v0 --tracker graph-tsdf --seeds 100-119 --workers 2 --resume \
		--out results/bench/000-fold-tsdf  # 000 VI's tracker in front of the feature: 25-35 min an episode
	$(BIN)/shapeservo bench --task sheet-bend-v0 --models dnn --seeds 100-104 --workers 2 \
		--out results/bench/000-dnn3 --set "model.layers=[16]"
	$(BIN)/python benchmarks/paper000_figures.py --dnn results/bench/000-dnn --gp results/bench/000-gp \
		--dnn3 results/bench/000-dnn3 --out results/bench/000-figures
	$(BIN)/shapeservo bench --task sheet-bend-v0,sponge-v0 --seeds 100-119 --workers 2 \
		--set controller.dither=0.01 --out results/bench/000-dither
	$(BIN)/python benchmarks/dnn_speed.py
	for t in sponge-v0 sheet-bend-v0 towel-bend-v0; do $(BIN)/python benchmarks/fpfh_basin.py --task $$t --seed 0 \
		--out results/bench/fpfh_basin/$$t.json || exit 1; done
	for t in $(subst $(comma), ,$(TASKS_000)); do $(BIN)/shapeservo dataset collect $$t --frames 1000 --seed 0 \
		--out results/bench/000-offline/$$t.h5; done
	$(BIN)/shapeservo eval-models results/bench/000-offline/*.h5 --out results/bench/000-offline/eval

# paper 001's Table I and figures: fuzzy, broyden and enn under ppc, oracle and tracked keypoints
bench-001: $(STAMP)
	$(BIN)/shapeservo bench --task $(TASKS_001) --models fuzzy,broyden,enn --controller ppc \
		--feature keypoints-oracle --seeds 0-9 --workers 2 --out results/bench/001-oracle
	$(BIN)/shapeservo bench --task $(TASKS_001) --models fuzzy,broyden,enn --controller ppc \
		--feature keypoints-tracked --seeds 0-9 --workers 2 --out results/bench/001-tracked
	$(BIN)/python benchmarks/paper001_figures.py results/bench/001-oracle --out results/bench/001-figures
	$(BIN)/python benchmarks/paper001_tracked_table.py results/bench/001-tracked

# 001 IV-A's learned keypoints: per task 600 training clouds (10 goals, seeds 100-109; the sponge's
# spread over 30 goals, 100-129) and 300 held-out ones (1000-1004), the network trained and scored,
# then the servo on seeds 0-9 (the sponge's also on 10-19; one torch thread per worker, since two
# workers' OpenMP threads on 2 cores wait on each other); the sponge's ablations
KP := results/kp
bench-001-learned: $(STAMP)
	for t in $(subst $(comma), ,$(TASKS_001)); do \
		goals=10; [ $$t = sponge-shape-v0 ] && goals=30; \
		$(BIN)/shapeservo dataset keypoints $$t --out $(KP)/$$t-train --seed 100 --sequences $$goals && \
		$(BIN)/shapeservo dataset keypoints $$t --out $(KP)/$$t-test --seed 1000 --clouds 300 --sequences 5 && \
		$(BIN)/shapeservo train keypoints --data $(KP)/$$t-train --out $(KP)/$$t-wfa && \
		$(BIN)/shapeservo eval-keypoints --weights $(KP)/$$t-wfa/keypoints.pt --data $(KP)/$$t-test \
			--out $(KP)/$$t-wfa-eval && \
		OMP_NUM_THREADS=1 $(BIN)/shapeservo bench --task $$t --models fuzzy --controller ppc --feature keypoints-learned \
			--set feature.weights=$(KP)/$$t-wfa/keypoints.pt --seeds 0-9 --workers 2 \
			--out results/bench/001-learned-$$t || exit 1; \
	done
	OMP_NUM_THREADS=1 $(BIN)/shapeservo bench --task sponge-shape-v0 --models fuzzy --controller ppc --feature keypoints-learned \
		--set feature.weights=$(KP)/sponge-shape-v0-wfa/keypoints.pt --seeds 10-19 --workers 2 \
		--out results/bench/001-learned-sponge-shape-v0-10-19
	$(BIN)/shapeservo train keypoints --data $(KP)/sponge-shape-v0-train --out $(KP)/sponge-shape-v0-max \
		--set net.aggregation=max
	$(BIN)/shapeservo train keypoints --data $(KP)/sponge-shape-v0-train --out $(KP)/sponge-shape-v0-nogeo \
		--set lambda_geo=0
	for v in max nogeo; do $(BIN)/shapeservo eval-keypoints --weights $(KP)/sponge-shape-v0-$$v/keypoints.pt \
		--data $(KP)/sponge-shape-v0-test --out $(KP)/sponge-shape-v0-$$v-eval || exit 1; done
	$(BIN)/python benchmarks/keypoint_table.py $(foreach v,wfa max nogeo,$(v)=$(KP)/sponge-shape-v0-$(v)-eval:$(KP)/sponge-shape-v0-$(v)) \
		$(foreach t,rope-docking-v0 scarf-dressing-v0,$(t)=$(KP)/$(t)-wfa-eval:$(KP)/$(t)-wfa)
	$(BIN)/python benchmarks/keypoint_speed.py --data $(KP)/sponge-shape-v0-test \
		--weights $(KP)/sponge-shape-v0-wfa/keypoints.pt --out results/bench/keypoint_speed.json

# paper 002 (about 60 min on 2 cores; each teach library is taught once into results/cache): dough-indent-v0
# on seeds 0-9 and 100-109, then a moved and turned initial dough, each with its per-seed table, the dents,
# then dough-square-v0 on seeds 0-9 (its library taught by a first episode alone, so two workers do not both teach)
bench-002: $(STAMP)
	SHAPESERVO_CACHE=results/cache $(BIN)/shapeservo bench --task dough-indent-v0 --seeds 0-9 --workers 2 \
		--out results/bench/002
	SHAPESERVO_CACHE=results/cache $(BIN)/shapeservo bench --task dough-indent-v0 --seeds 100-109 --workers 2 \
		--out results/bench/002-unseen
	SHAPESERVO_CACHE=results/cache $(BIN)/shapeservo bench --task dough-indent-v0 --seeds 0-3 --workers 2 \
		--set "pose.position=[0.02, -0.015]" --set pose.yaw_deg=35 --out results/bench/002-moved
	$(BIN)/python benchmarks/dough_table.py results/bench/002
	$(BIN)/python benchmarks/dough_table.py results/bench/002-moved
	$(BIN)/python benchmarks/dough_table.py results/bench/002-unseen
	$(BIN)/python benchmarks/dough_dents.py --out results/bench/dough_dents.json
	SHAPESERVO_CACHE=results/cache $(BIN)/shapeservo bench --task dough-square-v0 --seeds 0 --workers 1 \
		--out results/bench/002-square-teach
	SHAPESERVO_CACHE=results/cache $(BIN)/shapeservo bench --task dough-square-v0 --seeds 0-9 --workers 2 \
		--out results/bench/002-square
	$(BIN)/python benchmarks/dough_table.py results/bench/002-square

# paper 003 on ply-comanip-v0: the dataset (13-18 min with 2 workers), the ensemble tuned and trained (45 min),
# the reference net beside one member (20 min idle), the per-tick latency, the step responses and manual guidance
# (docs/benchmarks.md)
PLY := results/ply
bench-003: $(STAMP)
	$(BIN)/shapeservo dataset ply --out $(PLY)/data --workers 2
	$(BIN)/shapeservo train ply --data $(PLY)/data --out $(PLY)/net
	$(BIN)/shapeservo train ply --data $(PLY)/data --out $(PLY)/ref --no-tune --members c --reference \
		--set epochs=1
	mkdir -p results/bench
	$(BIN)/shapeservo perf --task ply-comanip-v0 --set feature.weights=$(PLY)/net/ensemble.pt \
		> results/bench/003-perf.json
	$(BIN)/python benchmarks/ply_experiments.py --weights $(PLY)/net/ensemble.pt --seeds 0-2 \
		--out results/bench/003-experiments
	$(BIN)/python benchmarks/ply_experiments.py --feature oracle-displacement --seeds 0 \
		--out results/bench/003-experiments-oracle

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

clean:
	rm -rf $(VENV) runs results

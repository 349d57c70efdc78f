# clfnet: every command a user runs. `make test` sets itself up on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: setup test test-fast lint demo data data-cpu data-learn data-learn512 train train-cpu evaluate overfit ui bench-labels bench-data bench-train bench-control bench-inference bench-render bench-loop robustness robustness-tool sweep sweep-recipe sweep-ui server compare learn-cpu learn-thesis

# The default dataset: the thesis's size (140,000 training + 10,000 validation samples).
SAMPLES ?= 150000
WORKERS ?= $(shell nproc)
DATA    ?= data/default.zarr
# make learn-cpu's grasp head: the recipe on this CPU (make robustness's default controller, the
# top rung of make sweep-recipe).
RECIPE  ?= configs/learn-grasp-tool.yaml
# The target that makes the recipe's store: data-learn (256x192), or data-learn512 for
# configs/learn-grasp-512.yaml.
LEARN_DATA ?= data-learn

setup: $(STAMP)

# pip, not uv: pip finds the torch wheels kept on this platform's local disk.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# --durations: the 25 slowest tests at the end of every run (CI's log too), where the time goes.
test: $(STAMP)
	$(PY) -m pytest -q --durations=25

# The loop while editing: every test but those marked slow (real processes stopped and resumed,
# servers, sweeps, the browser). `make test`, which CI runs, is the whole suite.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

lint: $(STAMP)
	$(PY) -m ruff check clfnet tests
	$(PY) -m ruff format --check clfnet tests

bench-labels: $(STAMP)
	$(PY) -m clfnet.bench labels

bench-data: $(STAMP)
	$(PY) -m clfnet.bench data

bench-train: $(STAMP)
	$(PY) -m clfnet.bench train

bench-control: $(STAMP)
	$(PY) -m clfnet.bench control

# The grasp head as the closed loop calls it at batch 1, 4 and 8 (a lockstep worker's K), 1 and 2
# threads: its network in eager PyTorch and in ONNX Runtime, beside the torch.export program of the
# whole controller (what the registered pyfunc model runs).
bench-inference: $(STAMP)
	$(PY) -m clfnet.bench inference

# The closed loop's rendering: TinyRenderer with and without the segmentation mask, at half the
# resolution, and OpenGL through EGL where it loads; each image's difference from the loop's.
bench-render: $(STAMP)
	$(PY) -m clfnet.bench render

# A trained controller's 100 held-out episodes run one at a time (the reference), in lockstep, with
# ONNX Runtime and at render scale 2, side by side on the same scenes (about 25 minutes on 2 cores).
# CHECKPOINT as clfnet evaluate's --checkpoint (default: make learn-cpu's grasp head).
CHECKPOINT ?= $(RECIPE)
bench-loop: $(STAMP)
	$(PY) -m clfnet.bench loop --checkpoint $(CHECKPOINT) --workers $(WORKERS)

# Generate (or resume) the default dataset; rerun after an interruption to continue.
data: $(STAMP)
	mkdir -p $(dir $(DATA))
	$(PY) -m clfnet generate --out $(DATA) --samples $(SAMPLES) --seed 0 --workers $(WORKERS)

# A CPU-sized dataset for configs/cpu.yaml and the sweep: 4,000 samples at 256x192, the grasp
# head's resolution (about 1.5 min on 2 cores; a finished one is left as it is).
data-cpu: $(STAMP)
	mkdir -p data
	$(PY) -m clfnet generate --out data/cpu.zarr --samples 4000 --seed 0 --width 256 --height 192 --workers $(WORKERS)

# The dataset of make learn-cpu and make compare: 10,000 samples at 256x192 (about 6 min on 2 cores).
data-learn: $(STAMP)
	mkdir -p data
	$(PY) -m clfnet generate --out data/learn.zarr --samples 10000 --seed 0 --width 256 --height 192 --workers $(WORKERS) --quiet

# The same 10,000 samples rendered at 512x384, for configs/learn-grasp-512.yaml.
data-learn512: $(STAMP)
	mkdir -p data
	$(PY) -m clfnet generate --out data/learn512.zarr --samples 10000 --seed 0 --width 512 --height 384 --workers $(WORKERS) --quiet

# Train configs/default.yaml (the grasp head, for a GPU) on the default dataset (rerun to resume);
# MODE=mono for one camera; CONFIG=configs/thesis.yaml for the thesis's head (the reproduction).
MODE   ?= stereo
CONFIG ?= configs/default.yaml
train: $(STAMP)
	$(PY) -m clfnet fit --config $(CONFIG) --set data.mode=$(MODE)

# The CPU-sized grasp head of configs/cpu.yaml on data/cpu.zarr (make data-cpu), 5 epochs; MODE=mono for one camera.
train-cpu: $(STAMP)
	$(PY) -m clfnet fit --config configs/cpu.yaml --set data.mode=$(MODE)

# The last trained checkpoint and the oracle, on the same held-out scenes, side by side.
EPISODES ?= 100
evaluate: $(STAMP)
	$(PY) -m clfnet evaluate --controller oracle --controller learned --checkpoint latest --episodes $(EPISODES) \
		--workers $(WORKERS)

# The learned controller on this CPU (issues 11, 35, 37): 10,000 samples, the grasp head (refined
# keypoints, bf16 where the CPU has it: issue 22) with a tool keypoint, which lets the loop
# correct the cameras' calibration from the arm it sees (issue 35), then 100 held-out episodes
# beside the oracle. RECIPE=configs/learn-grasp.yaml is the head without the tool keypoint;
# RECIPE=configs/learn-grasp-512.yaml LEARN_DATA=data-learn512 the recipe at twice the pixels.
# make learn-thesis: the thesis head with images and with the true cube poses (the reproduction,
# about half of the old recipe's time, answering nothing new), driven on the same scenes.
# Rerun: an interrupted step resumes, a finished one is reported. Figures in the README.
# LEARN_DRIVE: more options of the drive, e.g. "--presence episode --set settle_time=2" (the settle
# before the close and the episode's presence, off by default: docs/results.md).
LEARN_EPISODES ?= 100
LEARN_DRIVE    ?=
learn-cpu: $(LEARN_DATA)
	$(PY) -m clfnet fit --config $(RECIPE) --set trainer.progress_bar=false
	$(PY) -m clfnet evaluate --controller oracle --controller learned --episodes $(LEARN_EPISODES) --record 3 --workers $(WORKERS) \
		--checkpoint $(RECIPE) $(LEARN_DRIVE) --out runs/learn-cpu/evaluate

learn-thesis: data-learn
	$(PY) -m clfnet fit --config configs/learn-thesis.yaml --set trainer.progress_bar=false
	$(PY) -m clfnet fit --config configs/learn-thesis-state.yaml --set trainer.progress_bar=false
	$(PY) -m clfnet evaluate --controller learned --episodes $(LEARN_EPISODES) --record 3 --workers $(WORKERS) \
		--checkpoint configs/learn-thesis.yaml --checkpoint configs/learn-thesis-state.yaml \
		--out runs/learn-thesis/evaluate

# Sanity check: on one fixed batch of 32 samples without augmentation the training loss must fall
# 100-fold (about 90 s for both modes on 2 cores; configs/overfit.yaml says why lr 1e-3).
overfit: $(STAMP)
	mkdir -p data
	$(PY) -m clfnet generate --out data/overfit-32.zarr --samples 32 --seed 0 --width 80 --height 60 --workers $(WORKERS)
	$(PY) -m clfnet overfit --config configs/overfit.yaml --set data.mode=stereo
	$(PY) -m clfnet overfit --config configs/overfit.yaml --set data.mode=mono

# Optuna search (sweeps/default.yaml: the grasp head) on data/cpu.zarr, made first if missing;
# rerun to resume. SWEEP_WORKERS processes share the journal. CLOSED_LOOP=20: then every finished
# trial's model drives 20 held-out scenes and the report ranks the validation metrics against them.
SWEEP_WORKERS ?= 1
CLOSED_LOOP   ?=
sweep: data-cpu
	$(PY) -m clfnet sweep --config sweeps/default.yaml --workers $(SWEEP_WORKERS) \
		$(if $(CLOSED_LOOP),--closed-loop $(CLOSED_LOOP))

# The search whose top rung is make learn-cpu's recipe at its own budget, trial 0 the recipe
# (sweeps/recipe.yaml: successive halving on the closed-loop reach; about 10 h on 2 cores).
sweep-recipe: data-learn
	$(PY) -m clfnet sweep --config sweeps/recipe.yaml --workers $(SWEEP_WORKERS)

# Stereo against mono for the grasp head on data/learn.zarr (made first if missing): the same data,
# budget and seeds, the same 100 held-out scenes, compared scene by scene (about 2.5 h on 2 cores; it
# says before it starts). The stereo run of seed 0 is make learn-cpu's; rerun to resume.
# COMPARE_CONFIG=configs/learn-thesis.yaml compares the thesis head's modes.
SEEDS ?= 3
COMPARE_CONFIG ?= configs/learn-grasp.yaml
compare: data-learn
	$(PY) -m clfnet compare --config $(COMPARE_CONFIG) --seeds $(SEEDS) --episodes 100 --workers $(WORKERS)

# The robustness suite (clfnet robustness, issue 35): the oracle, the stereo grasp head of
# make learn-cpu (CHECKPOINT) and its open-loop variant, at nominal and under every factor at its
# default severities (clfnet robustness --list), on the same ROBUSTNESS_EPISODES held-out scenes.
# MONO_CHECKPOINT= adds a mono grasp head (one of make compare's). The default budget, 10 scenes
# of 70 worlds, takes at most about 3.6 hours on 2 cores (the estimate it prints first: a learned
# or open-loop episode at 18 s per worker, the open loop cheaper in fact; a screen, with intervals
# of +-30 points); the full suite is ROBUSTNESS_EPISODES=100 (ten times that on 2 cores, about
# 4.5 h with WORKERS=16). Rerun to resume: a finished cell is read back.
ROBUSTNESS_EPISODES ?= 10
MONO_CHECKPOINT ?=
robustness: $(STAMP)
	$(PY) -m clfnet robustness --controller oracle --controller learned --controller open-loop \
		--checkpoint $(CHECKPOINT) $(if $(MONO_CHECKPOINT),--checkpoint $(MONO_CHECKPOINT)) \
		--episodes $(ROBUSTNESS_EPISODES) --workers $(WORKERS) --lockstep 8 --runtime onnxruntime \
		--out runs/robustness --quiet

# The design that uses the arm (issue 35): make learn-cpu's grasp head, which has a tool keypoint
# (RECIPE; trained first unless it is, about 45 min alone on 2 cores in float32), driven with
# the scene config's calibration and with each camera's calibration corrected from the tool it
# sees, at nominal and under the camera factors, on the same ROBUSTNESS_EPISODES scenes.
robustness-tool: data-learn
	$(PY) -m clfnet fit --config $(RECIPE) --set trainer.progress_bar=false
	$(PY) -m clfnet robustness --controller learned --checkpoint $(RECIPE) \
		--calibration config --calibration tool --calibration hand-eye --calibration hand-eye-focal \
		--factor camera_pose --factor camera_one --factor focal \
		--episodes $(ROBUSTNESS_EPISODES) --workers $(WORKERS) --lockstep 8 --runtime onnxruntime \
		--out runs/robustness-tool --quiet

# An MLflow tracking server for several machines: runs in runs/server/mlflow.db (PostgreSQL when
# CLFNET_DB_URL=postgresql://... is set), artifacts proxied into runs/server/artifacts. It prints
# the MLFLOW_TRACKING_URI to export; SERVER_HOST=0.0.0.0 serves other machines (MLflow has no login).
SERVER_HOST ?= 127.0.0.1
SERVER_PORT ?= 5001
SERVER_ARTIFACTS ?= runs/server/artifacts
server: $(STAMP)
	$(PY) -m clfnet server --host $(SERVER_HOST) --port $(SERVER_PORT) --artifacts $(SERVER_ARTIFACTS)

# optuna-dashboard over the default journal storage, on this machine only.
sweep-ui: $(STAMP)
	$(VENV)/bin/optuna-dashboard runs/optuna/journal.log --host 127.0.0.1 --port 8080

# The MLflow UI over the embedded store written last (runs/mlflow.db, or the demo's
# runs/demo/mlflow.db; UI_DB= picks one), on this machine only, with MLflow's background job runner
# off (by default it starts 9 job workers, about 2.2 GB, for features clfnet does not use).
UI_DB ?= $(firstword $(shell ls -t runs/mlflow.db runs/demo/mlflow.db 2>/dev/null) runs/mlflow.db)
ui: $(STAMP)
	@echo "MLflow UI over $(UI_DB): http://127.0.0.1:5000"
	MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false $(VENV)/bin/mlflow ui \
		--backend-store-uri sqlite:///$(abspath $(UI_DB)) --host 127.0.0.1 --port 5000

# The main job on an embedded default: a small dataset, its summary, a few CPU epochs of training,
# then the oracle and the model just trained in a few closed-loop episodes. Starts afresh every
# time, and everything it writes (data, checkpoints, MLflow store, evaluation) is under $(DEMO).
DEMO          ?= runs/demo
DEMO_SAMPLES  ?= 256
DEMO_EPISODES ?= 5
demo: $(STAMP)
	rm -rf $(DEMO) && mkdir -p $(DEMO)
	$(PY) -m clfnet generate --out $(DEMO)/data.zarr --samples $(DEMO_SAMPLES) --seed 0 --width 160 --height 120 --workers $(WORKERS)
	$(PY) -m clfnet info $(DEMO)/data.zarr
	$(PY) -m clfnet show $(DEMO)/data.zarr --index 0 --out $(DEMO)/sample0.png
	$(PY) -m clfnet fit --config configs/demo.yaml --set data.path=$(DEMO)/data.zarr --set run.root=$(DEMO) \
		--set trainer.progress_bar=false
	$(PY) -m clfnet evaluate --controller oracle --controller learned --checkpoint $$(ls $(DEMO)/checkpoints/*/last.ckpt) \
		--episodes $(DEMO_EPISODES) --out $(DEMO)/evaluate --tracking-uri sqlite:///$(abspath $(DEMO))/mlflow.db

# hnf: set-up, the main job on an embedded shape, tests and benchmarks.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
RUNS   ?= runs
# the benchmark meshes (make meshes checks them): MESHES=DIR or HNF_MESHES=DIR for a copy elsewhere
HNF_MESHES ?= ../shared/meshes
MESHES ?= $(HNF_MESHES)
# where torch's wheel comes from: empty is pip's default index; TORCH_INDEX=URL passes --index-url URL
TORCH_INDEX ?=

.PHONY: help setup meshes demo test lint docs bench bench-fields bench-operators render mesh table1 table2 table2-arch bench-finetune image-gradients collisions advection advection-checks clean

# `make` alone lists the targets (below) instead of installing anything
.DEFAULT_GOAL := help

## help: list the targets with their `##` comments (this list)
help:
	@awk '/^## [a-z0-9-]+:/ { sub(/^## /, ""); n = index($$0, ":"); \
	  printf "  %-18s %s\n", substr($$0, 1, n - 1), substr($$0, n + 2); next } \
	  /^##/ { sub(/^## ?/, ""); printf "  %-18s %s\n", "", $$0 }' $(firstword $(MAKEFILE_LIST))

## setup: create .venv with torch 2.13.0 (from TORCH_INDEX: docs/install.md says what to pass for
## a CPU-only or a CUDA machine), hnf (editable) + test tools, and nerfstudio 1.1.5 without its
## dependencies (its field modules' few imports only) for the tests that check hnf against
## nerfstudio's own SDFField (hnf itself never imports nerfstudio)
NERFSTUDIO_TEST_DEPS := jaxtyping msgspec websockets imageio tensorboard
setup:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX),)
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -m pip install --quiet --no-deps nerfstudio==1.1.5 viser==0.2.7
	$(BIN)/python -m pip install --quiet $(NERFSTUDIO_TEST_DEPS)

## meshes: check the benchmark meshes in MESHES (or HNF_MESHES) against benchmarks/meshes.sha256;
## render, mesh, table1, table2 and the bench-* targets on the bunny need them (docs/install.md)
MESHES_HELP := pass MESHES=DIR (or HNF_MESHES=DIR) for a copy elsewhere; docs/install.md\#benchmark-meshes says where they come from
meshes:
	@test -d $(MESHES) || { echo "error: the benchmark meshes are not in $(MESHES): $(MESHES_HELP)" >&2; exit 2; }
	@cd $(MESHES) && sha256sum --quiet -c $(CURDIR)/benchmarks/meshes.sha256 \
	  || { echo "error: the meshes in $(MESHES) differ from benchmarks/meshes.sha256 (above): $(MESHES_HELP)" >&2; exit 1; }
	@echo "the $$(wc -l < benchmarks/meshes.sha256) benchmark meshes in $(MESHES) match benchmarks/meshes.sha256"

# a target that needs a missing mesh stops with one line (not make's "No rule to make target")
$(MESHES)/%.obj:
	@echo "error: $@ is missing (a benchmark mesh): $(MESHES_HELP)" >&2; exit 2

## demo: the main job on the built-in torus (no download, no shared file): train a
## field, then autodiff vs polynomial-fit normals (errors against the exact torus) and
## mean curvature; ends with a short summary (errors, files, what opens them)
demo:
	HNF=$(BIN)/hnf PYTHON=$(BIN)/python bash examples/quickstart.sh $(RUNS)/quickstart

## test: the whole test suite (what CI runs), spread over one pytest-xdist worker per core (at
## most 4) with one thread each: the tests' fields are tiny, two threads per process on a busy
## 2-core machine oversubscribe it (measured 5x slower). Two workers on 2 cores, empty cache:
## 485 s here (one process took 983 s in CI). TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= auto
test:
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --maxprocesses 4 --dist loadfile

## lint: ruff over the code, tests, benchmarks and examples (what CI runs)
lint:
	$(BIN)/ruff check hnf_cli tests benchmarks examples

## docs: build the documentation site from docs/*.md into site/ (mkdocs-material);
## --strict turns a broken link or a page missing from the nav into an error (CI runs it)
docs:
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

## bench: the performance report of issue 6, one part after the other (do not use -j: the
## parts time themselves), then $(BENCH_RESULTS)/bench.{md,json} (target | measured | met?).
## Each part is a target too; all but bench-fields need ../shared/meshes and the bunny field
## $(RUNS)/bunny.ckpt (trained when missing, never retrained when the mesh looks newer).
##   make bench                    full report in benchmarks/results/ (about an hour, idle 2-core CPU)
##   make bench BENCH_QUICK=1      smoke run in benchmarks/results/quick/: tiny sizes, single repeats
##   make bench BENCH_THREADS=1    OMP_NUM_THREADS=1 for every part (steadier on a busy CPU)
BENCH_QUICK   ?=
BENCH_THREADS ?=
BENCH_PY      := $(if $(BENCH_THREADS),OMP_NUM_THREADS=$(BENCH_THREADS) ,)$(BIN)/python
BENCH_CKPT    := $(RUNS)/bunny.ckpt
BENCH_CKPT_DEP := $(if $(wildcard $(BENCH_CKPT)),,$(BENCH_CKPT))
BENCH_MESH    := $(MESHES)/bunny.obj
ifeq ($(BENCH_QUICK),1)
BENCH_RESULTS       := benchmarks/results/quick
# bench_fields.py always writes benchmarks/results/fields.*: pointed elsewhere so a smoke
# run leaves the measured figures alone
BENCH_FIELDS        := $(BENCH_PY) -c 'import sys; from pathlib import Path; sys.path.insert(0, "benchmarks"); \
  import bench_fields as b; b.RESULTS = Path("$(BENCH_RESULTS)"); sys.argv = ["bench_fields.py", "--repeats", "1"]; \
  b.main()'
BENCH_ACCURACY_OPTS := --points 1024
BENCH_SPEED_OPTS    := --quick --queries 2048 --repeats 1 --parts a,b,d
BENCH_SAMPLES_OPTS  := --quick
BENCH_MEMORY_OPTS   := --quick
BENCH_E2E_OPTS      := --quick --checkpoint $(BENCH_CKPT) --workdir $(RUNS)/bench-e2e-quick
BENCH_E2E_DEP       := $(BENCH_CKPT_DEP)
BENCH_COMPILE_OPTS  := --quick --n 4096 --points 4096 --repeats 3 --workdir $(RUNS)/bench-compile-quick
BENCH_MESH_OPTS     := --quick --resolution 64 --large 0 --workdir $(RUNS)/bench-mesh-quick
BENCH_SUMMARY_OPTS  := --quick
BENCH_GRADIENTS_OPTS := --quick --points 2048 --repeats 1 --gad-queries 128 --gad-k 16
else
BENCH_RESULTS       := benchmarks/results
BENCH_FIELDS        := $(BENCH_PY) benchmarks/bench_fields.py
BENCH_ACCURACY_OPTS :=
BENCH_SPEED_OPTS    :=
BENCH_SAMPLES_OPTS  :=
BENCH_MEMORY_OPTS   :=
BENCH_E2E_OPTS      := --workdir $(RUNS)/bench-e2e
BENCH_E2E_DEP       :=
BENCH_COMPILE_OPTS  := --workdir $(RUNS)/bench-compile
BENCH_MESH_OPTS     := --workdir $(RUNS)/bench-mesh
BENCH_SUMMARY_OPTS  :=
BENCH_GRADIENTS_OPTS :=
endif

.PHONY: bench-samples bench-memory bench-end-to-end bench-compile bench-mesh bench-summary
.PHONY: bench-gradients bench-gpu

bench: bench-fields bench-operators bench-samples bench-memory bench-end-to-end bench-compile bench-mesh bench-gradients
	$(BENCH_PY) benchmarks/summary.py --results $(BENCH_RESULTS) $(BENCH_SUMMARY_OPTS)

## bench-fields: part of make bench: field evaluation, training and fine-tuning steps vs the reference field
bench-fields:
	@mkdir -p $(BENCH_RESULTS)
	$(BENCH_FIELDS)

## bench-operators: part of make bench: operator accuracy and speed on the bunny vs the authors' set-up
bench-operators: $(BENCH_CKPT_DEP)
	$(BENCH_PY) benchmarks/operator_accuracy.py --checkpoint $(BENCH_CKPT) --mesh $(BENCH_MESH) \
	  --out $(BENCH_RESULTS)/operator_accuracy $(BENCH_ACCURACY_OPTS)
	$(BENCH_PY) benchmarks/operator_speed.py --checkpoint $(BENCH_CKPT) --mesh $(BENCH_MESH) \
	  --out $(BENCH_RESULTS)/operator_speed $(BENCH_SPEED_OPTS)

## bench-samples: part of make bench: mean angle error against k for each sampler
bench-samples: $(BENCH_CKPT_DEP)
	$(BENCH_PY) benchmarks/bench_samples.py --checkpoint $(BENCH_CKPT) --mesh $(BENCH_MESH) \
	  --out $(BENCH_RESULTS)/samples $(BENCH_SAMPLES_OPTS)

## bench-memory: part of make bench: peak RSS at 2^14 and 2^22 queries against --max-memory
bench-memory: $(BENCH_CKPT_DEP)
	$(BENCH_PY) benchmarks/bench_memory.py --checkpoint $(BENCH_CKPT) --out $(BENCH_RESULTS)/memory $(BENCH_MEMORY_OPTS)

## bench-end-to-end: part of make bench: hnf train, normals and evaluate on the bunny, timed
# the full run trains its own field with `hnf train` defaults (the figure includes training)
bench-end-to-end: $(BENCH_E2E_DEP)
	$(BENCH_PY) benchmarks/bench_end_to_end.py --mesh $(BENCH_MESH) --out $(BENCH_RESULTS)/end_to_end $(BENCH_E2E_OPTS)

## bench-compile: part of make bench: --compile vs eager with the threads a user gets by default and with one
## (each in a child process, whatever BENCH_THREADS says); the summary fails when compiled
## is slower than eager at the default setting
bench-compile: $(BENCH_CKPT_DEP)
	@mkdir -p $(BENCH_RESULTS)
	$(BIN)/python benchmarks/bench_compile.py --checkpoint $(BENCH_CKPT) --out $(BENCH_RESULTS)/compile $(BENCH_COMPILE_OPTS)

## bench-first-run: the first run on a fresh machine (issue 35): hnf normals --n 65536, render 512
##   (ad,polyfit), mesh 256^3, finetune and evaluate (defaults) on the bunny field, each with an empty
##   compile cache, then warm, then --no-compile; default threads, a fresh process each
.PHONY: bench-first-run
bench-first-run: $(BENCH_CKPT_DEP)
	@mkdir -p $(BENCH_RESULTS)
	$(BIN)/python benchmarks/bench_first_run.py --checkpoint $(BENCH_CKPT) --mesh $(MESHES)/bunny.obj \
	  --out $(BENCH_RESULTS)/first-run

## bench-mesh: part of make bench: hnf mesh on the bunny (vertex-normal error vs the mesh's own
## normals and FD's at 256^3, wall time, peak RSS at 512^3)
bench-mesh: $(BENCH_CKPT_DEP)
	@mkdir -p $(BENCH_RESULTS)
	$(BIN)/python benchmarks/bench_mesh.py --checkpoint $(BENCH_CKPT) --mesh $(BENCH_MESH) --out $(BENCH_RESULTS)/mesh $(BENCH_MESH_OPTS)

## bench-gradients: part of make bench, one thread: fine-tuning, eikonal and GAD steps against their
## references and a pure-PyTorch batched hash encoding; compiled forward against a gather floor
bench-gradients:
	@mkdir -p $(BENCH_RESULTS)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python benchmarks/bench_gradients.py --out $(BENCH_RESULTS)/gradients $(BENCH_GRADIENTS_OPTS)

## bench-gpu: one prepared script on --device cuda (forward, training and fine-tuning steps, normals
## at 2^20 points, eager and compiled); skips with one line, exit 0, where there is no CUDA
bench-gpu:
	@mkdir -p $(BENCH_RESULTS)
	$(BIN)/python benchmarks/bench_gpu.py --out $(BENCH_RESULTS)/gpu

## bench-native: normals of NeuS, Neuralangelo and instant-nsr-pl runs (fitted to the torus, saved as
## each trainer writes them) read by hnf: AD, polyfit, fd and the framework's own rule (issue 41);
## a few minutes each, into benchmarks/results/native_*.{md,json}
.PHONY: bench-native
bench-native:
	$(BENCH_PY) benchmarks/bench_native_neus.py --seed 0 --threads 1
	$(BENCH_PY) benchmarks/bench_native_neuralangelo.py --seed 0 --threads 1
	$(BENCH_PY) benchmarks/bench_native_instant_nsr.py --seed 0 --threads 1

## bench-sigma: --sigma auto / adaptive vs a fine ground-truth sweep on the trained default fields in
## $(SIGMA_FIELDS) and a torus field (issue 16); a rerun measures only the shapes not done yet
SIGMA_FIELDS ?= $(RUNS)/fields
.PHONY: bench-sigma
bench-sigma: $(RUNS)/torus.ckpt
	@mkdir -p $(BENCH_RESULTS)/sigma
	$(BENCH_PY) benchmarks/bench_sigma.py --fields $(SIGMA_FIELDS) --meshes $(MESHES) --torus $(RUNS)/torus.ckpt \
	  --out $(BENCH_RESULTS)/sigma

## bench-sigma-limits: what field evaluations can tell about the best sigma (issue 16's misses):
##   coherence of the error along normals, Richardson, per-point bounds, uncertainty ranking,
##   for the ngp fields in $(SIGMA_FIELDS) and the dense ones in $(SIGMA_FIELDS)/dense
.PHONY: bench-sigma-limits
bench-sigma-limits:
	$(BENCH_PY) benchmarks/bench_sigma_limits.py --fields $(SIGMA_FIELDS) --meshes $(MESHES) --label ngp \
	  --out $(BENCH_RESULTS)/sigma-limits
	$(BENCH_PY) benchmarks/bench_sigma_limits.py --fields $(SIGMA_FIELDS)/dense --meshes $(MESHES) --label dense \
	  --points-seed 11 --selection-seed 5 --out $(BENCH_RESULTS)/sigma-limits

$(RUNS)/torus.ckpt:
	@mkdir -p $(RUNS)
	$(BIN)/hnf train --shape torus -o $@ --force

## bench-frontier: accuracy per evaluation of the fit (issue 32): error against k for each sampler
##   (iid, sobol, shared, antithetic, sobol-antithetic, spherical), normals, curvature and GAD, at
##   sigma 0.01 and each shape's best; first on the calibration shapes that chose the defaults
##   (benchmarks/calibration_shapes.py, seed-1 points), then on the shared meshes' default fields in
##   $(T1) and the torus (seed-0 points, the report). Trains the fields that are missing.
CALIBRATION := $(RUNS)/calibration
CAL_SHAPES  := box capsule thin-torus bumpy-sphere
.PHONY: bench-frontier bench-frontier-calibration
## bench-frontier-calibration: the calibration half of bench-frontier (the shapes that chose the defaults)
bench-frontier-calibration: $(CAL_SHAPES:%=$(CALIBRATION)/%.ckpt)
	$(BENCH_PY) benchmarks/bench_frontier.py --fields $(CALIBRATION) --meshes $(CALIBRATION) --points-seed 1 \
	  --out $(BENCH_RESULTS)/frontier-calibration
	$(BENCH_PY) benchmarks/bench_frontier.py --fields $(CALIBRATION) --meshes $(CALIBRATION) --points-seed 1 \
	  --points 2048 --targets gad --samplers iid,sobol,antithetic,sobol-antithetic,spherical \
	  --out $(BENCH_RESULTS)/frontier-calibration-gad

## bench-sigma-reference: --sigma auto --reference (issue 34) against the ground-truth oracle: a dense
##   and a sparse noisy cloud of each mesh's vertices and the training mesh (--reference source), on
##   $(T1)'s fields and the torus; the criterion's settings and CURVATURE_FROM_NORMALS were chosen on
##   the calibration shapes (bench-sigma-reference-calibration, seed-1 points)
.PHONY: bench-sigma-reference bench-sigma-reference-calibration
## bench-sigma-reference-calibration: the criterion's settings and CURVATURE_FROM_NORMALS on the calibration shapes
bench-sigma-reference-calibration: $(CAL_SHAPES:%=$(CALIBRATION)/%.ckpt)
	$(BENCH_PY) benchmarks/bench_sigma_reference.py --fields $(CALIBRATION) --meshes $(CALIBRATION) \
	  --points-seed 1 --calibrate --out $(BENCH_RESULTS)/sigma-reference-calibration

$(CALIBRATION)/%.obj:
	@mkdir -p $(CALIBRATION)
	$(BIN)/python benchmarks/calibration_shapes.py --out $(CALIBRATION)

.PRECIOUS: $(CALIBRATION)/%.ckpt $(CALIBRATION)/%.obj
$(CALIBRATION)/%.ckpt: | $(CALIBRATION)/%.obj
	$(HNF) train $| -o $@ --force --quiet --json > $(CALIBRATION)/$*.train.json

## bench-scale: scaling out (issue 19): peak RSS of `hnf normals --points pts.h5` at 2^16 and 2^24
## queries, --workers 2 vs --workers 1 on 2^20 queries, per-task overhead, a model of a cluster
## (not part of make bench; a shared machine pollutes the throughput: note the load average)
ifeq ($(BENCH_QUICK),1)
BENCH_SCALE_OPTS := --quick --workdir $(RUNS)/bench-scale-quick
else
BENCH_SCALE_OPTS := --workdir $(RUNS)/bench-scale
endif
.PHONY: bench-scale
bench-scale: $(BENCH_CKPT_DEP)
	@mkdir -p $(BENCH_RESULTS)
	$(BIN)/python benchmarks/bench_scale.py --checkpoint $(BENCH_CKPT) --out $(BENCH_RESULTS)/scale $(BENCH_SCALE_OPTS)

## bench-summary: reassemble benchmarks/results/bench.md from the parts already run
bench-summary:
	$(BENCH_PY) benchmarks/summary.py --results $(BENCH_RESULTS) $(BENCH_SUMMARY_OPTS)

$(RUNS)/bunny.ckpt: $(MESHES)/bunny.obj
	@mkdir -p $(RUNS)
	$(BIN)/hnf train $< -o $@ --force

## render: sphere-traced pictures of the bunny field with AD, FD and polynomial-fit normals
##   beside the mesh itself, with per-pixel angle-error panels (trains $(RUNS)/bunny.ckpt if missing)
##   make render                                              512x512 to runs/render-bunny.png
##   make render RENDER_RES=256 RENDER_OUT=docs/render-bunny.png   the README's picture
RENDER_RES ?= 512
RENDER_OUT ?= $(RUNS)/render-bunny.png
# the checkpoint is a prerequisite only when missing: ../shared is laid anew each session,
# so its newer mesh would otherwise retrain an existing field
render: $(if $(wildcard $(RUNS)/bunny.ckpt),,$(RUNS)/bunny.ckpt)
	@test -f $(MESHES)/bunny.obj || { echo "error: $(MESHES)/bunny.obj is missing (a benchmark mesh): $(MESHES_HELP)" >&2; exit 2; }
	$(THREADS_ENV)HNF=$(BIN)/hnf PYTHON=$(BIN)/python REPORT=$(RUNS)/render-bunny-$(RENDER_RES).json \
	  bash examples/render_bunny.sh $(RUNS)/bunny.ckpt $(MESHES)/bunny.obj $(RENDER_OUT) $(RENDER_RES)

## mesh: hnf mesh of the bunny field at 256^3 with polyfit vertex normals, checked against the mesh,
##   and the picture of it with its polyfit normals beside its own normals (docs/mesh-bunny.png)
MESH_OUT ?= docs/mesh-bunny.png
mesh: $(if $(wildcard $(RUNS)/bunny.ckpt),,$(RUNS)/bunny.ckpt)
	@test -f $(MESHES)/bunny.obj || { echo "error: $(MESHES)/bunny.obj is missing (a benchmark mesh): $(MESHES_HELP)" >&2; exit 2; }
	@mkdir -p $(RUNS)/mesh
	$(HNF) mesh $(RUNS)/bunny.ckpt -o $(RUNS)/mesh/bunny.ply --mesh $(MESHES)/bunny.obj --force
	$(BIN)/python examples/mesh_picture.py $(RUNS)/mesh/bunny.ply $(MESH_OUT)

## table1: the paper's Table 1 on every mesh in $(MESHES) (trains what is missing)
##   make table1 MESHES=../shared/meshes ARCH=ngp        light settings (about an hour on 2 CPU cores)
##   make table1 FULL=1                                  the paper's settings (hours per shape here)
##   safe under make -j2; add THREADS=1 so two jobs do not oversubscribe the cores
ARCH    ?= ngp
FULL    ?=
THREADS ?=
# THREADS_ENV prefixes a recipe's command; HNF is such a command (never pass it as a program path)
THREADS_ENV := $(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)
HNF     := $(THREADS_ENV)$(BIN)/hnf
SHAPES  := $(basename $(notdir $(wildcard $(MESHES)/*.obj)))
T1      := $(RUNS)/table1-$(ARCH)$(if $(FULL),-full,)
# the paper's samples for every fit of Table 1 (i.i.d. Gaussian, k = 256), whatever hnf's defaults are
PAPER_SAMPLES := --sampler iid --k 256
ifeq ($(FULL),1)
TRAIN_OPTS := --steps 10000
SWEEP_OPTS := --eval-points 16384 --fine 20 $(PAPER_SAMPLES)
AUX_SWEEP  := --eval-points 16384 --fine 20 $(PAPER_SAMPLES)
EVAL_OPTS  := --eval-points 262144 --mc-resolution 256 $(PAPER_SAMPLES)
T1_SETTINGS := full: 10^4 training steps, sweeps of 16384 points with 20 fine values, 256^3 marching cubes
else
TRAIN_OPTS :=
SWEEP_OPTS := --eval-points 2048 --fine 8 $(PAPER_SAMPLES)
AUX_SWEEP  := --eval-points 1024 --fine 0 $(PAPER_SAMPLES)
EVAL_OPTS  := --eval-points 8192 --mc-resolution 128 $(PAPER_SAMPLES)
T1_SETTINGS := light: 1000 training steps, sweeps of 2048 points with 8 fine values (GAD, SFD_256: 1024, coarse only)
endif

# the reports of bench-frontier and bench-sigma-reference (above) need SHAPES and T1, defined here
bench-frontier: bench-frontier-calibration $(SHAPES:%=$(T1)/%.ckpt) $(RUNS)/torus.ckpt
	$(BENCH_PY) benchmarks/bench_frontier.py --fields $(T1) --meshes $(MESHES) --torus $(RUNS)/torus.ckpt \
	  --points 2048 --points-seed 0 --best-sigma --out $(BENCH_RESULTS)/frontier
bench-sigma-reference: $(SHAPES:%=$(T1)/%.ckpt) $(RUNS)/torus.ckpt
	$(BENCH_PY) benchmarks/bench_sigma_reference.py --fields $(T1) --meshes $(MESHES) --torus $(RUNS)/torus.ckpt \
	  --points-seed 0 --out $(BENCH_RESULTS)/sigma-reference

# ENGINE=dask: the missing fields are trained first as one `hnf batch` (Dask tasks on a local
# cluster of WORKERS processes, one thread each), then the per-shape steps run as usual
ENGINE  ?=
WORKERS ?= 2
ifeq ($(ENGINE),dask)
table1: table1-dask-train
endif
table1: $(T1)/table1.md

## table1-dask-train: the fields of Table 1 not trained yet, as one `hnf batch` on WORKERS processes
## (what `make table1 ENGINE=dask` runs first)
.PHONY: table1-dask-train
table1-dask-train:
	@mkdir -p $(T1)
	@: > $(T1)/train-jobs.txt
	@$(foreach s,$(SHAPES),$(if $(wildcard $(T1)/$(s).ckpt),,echo "hnf train $(MESHES)/$(s).obj -o $(T1)/$(s).ckpt \
	  --arch $(ARCH) $(TRAIN_OPTS) --force --quiet" >> $(T1)/train-jobs.txt;))
	if grep -q . $(T1)/train-jobs.txt; then $(BIN)/hnf batch $(T1)/train-jobs.txt --workers $(WORKERS) --force; fi

# keep trained fields: make would otherwise delete them as intermediate files
.PRECIOUS: $(T1)/%.ckpt

$(T1)/table1.md: $(SHAPES:%=$(T1)/%.eval.json)
	@$(if $(SHAPES),:,echo "error: no benchmark mesh (.obj) in $(MESHES): $(MESHES_HELP)" >&2; exit 2)
	$(BIN)/python benchmarks/tables.py table1 $@ $^ --arch $(ARCH) --settings "$(T1_SETTINGS)"

$(T1)/%.ckpt: | $(MESHES)/%.obj
	@mkdir -p $(T1)
	$(HNF) train $| -o $@ --arch $(ARCH) $(TRAIN_OPTS) --force --quiet --json > $(T1)/$*.train.json

$(T1)/%.eval.json: $(T1)/%.ckpt
	set -e; m=$(MESHES)/$*.obj; p=$(T1)/$*; \
	s=$$($(HNF) sweep-sigma $< --mesh $$m --target normals -m polyfit $(SWEEP_OPTS) -o $$p.sweep-normals-polyfit.json --force --quiet); \
	h=$$($(HNF) sweep-sigma $< --mesh $$m --target normals -m fd $(SWEEP_OPTS) -o $$p.sweep-normals-fd.json --force --quiet); \
	g=$$($(HNF) sweep-sigma $< --mesh $$m --target normals -m gad $(AUX_SWEEP) -o $$p.sweep-normals-gad.json --force --quiet); \
	sh=$$($(HNF) sweep-sigma $< --mesh $$m --target normals -m sfd256 $(AUX_SWEEP) -o $$p.sweep-normals-sfd256.json --force --quiet); \
	cs=$$($(HNF) sweep-sigma $< --mesh $$m --target curvature -m polyfit $(SWEEP_OPTS) -o $$p.sweep-curvature-polyfit.json --force --quiet); \
	ch=$$($(HNF) sweep-sigma $< --mesh $$m --target curvature -m fd $(SWEEP_OPTS) -o $$p.sweep-curvature-fd.json --force --quiet); \
	$(HNF) evaluate $< --mesh $$m --sigma $$s --h $$h --gad-sigma $$g --sfd-h $$sh --curvature-sigma $$cs \
	  --curvature-h $$ch $(EVAL_OPTS) -o $@.tmp.json --force --quiet > /dev/null; \
	mv $@.tmp.json $@; mv $@.tmp.md $(T1)/$*.eval.md

## bench-finetune: fine-tuning variants (the defaults, the old defaults, no surface weight, no
##   jitter, and sigma 0.007 / k 128 / surface weight 30 without and with it, docs/design-notes.md) on
##   FT_CALIBRATION shapes' pre-trained fields in $(RUNS)/table2-ngp, judged on seed-1 points:
##   AD angle ratio, Chamfer, F-score, surface drift (how hnf finetune's defaults were chosen)
FT_CALIBRATION ?= bunny fandisk
comma := ,
space := $(empty) $(empty)
bench-finetune:
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/python benchmarks/bench_finetune.py --fields $(RUNS)/table2-ngp \
	  --meshes $(MESHES) --shapes $(subst $(space),$(comma),$(strip $(FT_CALIBRATION))) --points-seed 1 \
	  --variant default= --variant old-default=lam:3e-4,surface_weight:0,warmup:0,weight_average:0,steps:400,jitter:0 \
	  --variant no-surface-weight=surface_weight:0 --variant no-jitter=jitter:0 \
	  --variant sigma7-k128-sw30=sigmas:0.007,k:128,surface_weight:30,jitter:0 \
	  --variant jitter-sigma7-k128-sw30=sigmas:0.007,k:128,surface_weight:30 \
	  -o benchmarks/results/finetune-variants.jsonl

## table2: the paper's Table 2 (effect of fine-tuning) on TABLE2_SHAPES for each of TABLE2_ARCHS:
## per shape the pre-trained field, two baselines trained from scratch (eikonal, FD-eikonal,
## weight 1e-3), FD and polynomial-fit fine-tuning of the pre-trained field; each model's AD
## normals and marching-cubes surface by hnf evaluate, plus an accuracy-vs-time plot
##   make table2                      all meshes, ngp and dense, light settings (hnf finetune's defaults)
##   make table2 TABLE2_ARCHS=dense T2_VARIANTS="pre ft-fd ft-polyfit"   one grid, no baselines
##   make table2 PRE_FIELDS=DIR       take DIR/SHAPE.ckpt as the pre-trained fields (of TABLE2_ARCHS' one arch)
##   make table2 FULL=1               the paper's ensembles and 4000 steps (hours here)
TABLE2_SHAPES ?= $(SHAPES)
TABLE2_ARCHS  ?= ngp dense
PRE_FIELDS    ?=
T2      := $(RUNS)/table2-$(ARCH)$(if $(FULL),-full,)
T2_VARIANTS ?= pre eikonal fd-eikonal ft-fd ft-polyfit
# polynomial-fit targets: the paper's i.i.d. k = 256 in the full run; the light run pins the samples
# its documented numbers were measured with (shared k = 64, hnf finetune's default of 2026-12-18)
ifeq ($(FULL),1)
FT_POLY_OPTS := --steps 4000 --sigmas 1e-3,6e-3 --pool-size 262144 --sampler iid --k 256
FT_FD_OPTS   := --steps 4000 --hs 0.0625,0.03125,0.015625,0.0078125,0.00390625 --pool-size 262144
T2_EVAL_OPTS := --eval-points 262144 --mc-resolution 256
T2_SETTINGS  := full: the paper's ensembles, 4000 steps, polyfit targets iid k 256
else
FT_POLY_OPTS := --sampler shared --k 64
FT_FD_OPTS   := --hs 0.015625
T2_EVAL_OPTS := --eval-points 8192 --mc-resolution 128
T2_SETTINGS  := light: hnf finetune's 600 steps, polyfit targets shared k 64, 8192 evaluation points
endif

table2:
	$(foreach a,$(TABLE2_ARCHS),$(MAKE) table2-arch ARCH=$(a) &&) true

## table2-arch: Table 2 for one grid, ARCH (ngp, dense or triplane) in $(RUNS)/table2-ARCH
table2-arch: $(T2)/table2.md

# trained fields depend on their mesh order-only: ../shared is laid anew each session and
# its fresh timestamps must not retrain existing fields

# keep every trained field: each pattern must be listed as its rule spells it, else make
# deletes the checkpoints as intermediate files once the evaluations exist
.PRECIOUS: $(T2)/%.pre.ckpt $(T2)/%.eikonal.ckpt $(T2)/%.fd-eikonal.ckpt $(T2)/%.ft-polyfit.ckpt $(T2)/%.ft-fd.ckpt

$(T2)/table2.md: $(foreach s,$(TABLE2_SHAPES),$(T2_VARIANTS:%=$(T2)/$(s).%.eval.json))
	@$(if $(TABLE2_SHAPES),:,echo "error: no benchmark mesh (.obj) in $(MESHES): $(MESHES_HELP)" >&2; exit 2)
	$(BIN)/python benchmarks/tables.py table2 $@ $(T2) $(TABLE2_SHAPES) --arch $(ARCH) --settings "$(T2_SETTINGS)"

ifeq ($(PRE_FIELDS),)
$(T2)/%.pre.ckpt: | $(MESHES)/%.obj
	@mkdir -p $(T2)
	$(HNF) train $| -o $@ --arch $(ARCH) $(TRAIN_OPTS) --force --quiet --json > $(T2)/$*.pre.run.json
else
$(T2)/%.pre.ckpt: | $(PRE_FIELDS)/%.ckpt
	@mkdir -p $(T2)
	cp $| $@
endif

$(T2)/%.eikonal.ckpt: | $(MESHES)/%.obj
	@mkdir -p $(T2)
	$(HNF) train $| -o $@ --arch $(ARCH) $(TRAIN_OPTS) --eikonal 1e-3 --force --quiet --json \
	  > $(T2)/$*.eikonal.run.json

$(T2)/%.fd-eikonal.ckpt: | $(MESHES)/%.obj
	@mkdir -p $(T2)
	$(HNF) train $| -o $@ --arch $(ARCH) $(TRAIN_OPTS) --fd-eikonal 1e-3 --fd-h 0.015625 --force --quiet --json \
	  > $(T2)/$*.fd-eikonal.run.json

# fine-tuning judges its members (and draws its curve) on ground-truth points of seed 1,
# disjoint from the evaluation's seed-0 points
$(T2)/%.ft-polyfit.ckpt: $(T2)/%.pre.ckpt
	$(HNF) finetune $< -o $@ --target polyfit $(FT_POLY_OPTS) --mesh $(MESHES)/$*.obj --eval-points 4096 \
	  --seed 1 --plot $(T2)/$*.ft-polyfit.png --force --quiet --json > $(T2)/$*.ft-polyfit.run.json

$(T2)/%.ft-fd.ckpt: $(T2)/%.pre.ckpt
	$(HNF) finetune $< -o $@ --target fd $(FT_FD_OPTS) --mesh $(MESHES)/$*.obj --eval-points 4096 \
	  --seed 1 --plot $(T2)/$*.ft-fd.png --force --quiet --json > $(T2)/$*.ft-fd.run.json

$(T2)/%.eval.json: $(T2)/%.ckpt
	$(HNF) evaluate $< --mesh $(MESHES)/$(firstword $(subst ., ,$*)).obj --methods ad --curvature-methods '' \
	  $(T2_EVAL_OPTS) -o $@.tmp.json --force --quiet > /dev/null
	mv $@.tmp.json $@; mv $@.tmp.md $(T2)/$*.eval.md

## image-gradients: the paper's appendix B.2 on a photograph bundled with scikit-image:
##   fit a 2D hash-grid field, compare AD / FD / polynomial-fit / fine-tuned AD gradients
##   with the Sobel gradient; figure and metrics.json in $(RUNS)/image-gradients
##   (5 minutes on 2 busy CPU cores; IMAGE=astronaut-grey for another image, THREADS=1)
IMAGE ?= camera
image-gradients:
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/python examples/image_gradients.py --image $(IMAGE) \
	  --out $(RUNS)/image-gradients

## collisions: the paper's section 5.2: a hash-grid SDF of a sphere, 2^18 random head-on
##   elastic collisions of two copies, impulse along the AD or the polynomial-fit contact
##   normal; mean rebound error, trajectories and histogram in $(RUNS)/collisions
##   (8 minutes on the shared 2-core CPU; COLLISION_OPTS="--trials 1000000" for the paper's count)
COLLISION_OPTS ?=
collisions:
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/python examples/collisions.py --out $(RUNS)/collisions \
	  $(COLLISION_OPTS)

## advection: the paper's section 5.3: a Gaussian pulse advected by a 2D dense-grid field
##   refitted every step (implicit midpoint rule by 3 fixed-point refits, dt 0.05, 100 steps),
##   grad u by AD or the polynomial fit (sigma 0.01), a forward-Euler polynomial-fit run,
##   the upwind grid solver and the Fourier-space ideal schemes; MSE-vs-time plot and snapshots
##   in $(RUNS)/advection (about 1 hour on the shared 2-core CPU; ADVECTION_OPTS=--quick,
##   ADVECTION_OPTS="--integrator euler --sigmas 0.02,0.08" for the paper's text)
ADVECTION_OPTS ?=
advection:
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/python examples/advection.py --out $(RUNS)/advection \
	  $(ADVECTION_OPTS)

## advection-checks: the two checks of `make advection`: RK4 to t = 2 s (same field and
##   sigma), and sigma 0.01 / 0.02 on another pulse (centre (-0.5, -0.7), std 0.12, seed 1)
##   to t = 1 s; into $(RUNS)/advection-rk4 and $(RUNS)/advection-sigma (over an hour on the shared CPU)
advection-checks:
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/python examples/advection.py --out $(RUNS)/advection-rk4 \
	  --integrator rk4 --no-ad --check-integrators= --steps 40 --snapshots 0,1,2
	$(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/python examples/advection.py --out $(RUNS)/advection-sigma \
	  --no-ad --check-integrators= --sigmas 0.01,0.02 --center=-0.5,-0.7 --std 0.12 --seed 1 --steps 20 \
	  --snapshots 0,0.5,1

## clean: remove $(RUNS), benchmarks/results, the built site and the pytest cache
clean:
	rm -rf $(RUNS) benchmarks/results site .pytest_cache

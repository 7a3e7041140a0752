# hnf: set-up, the main job on an embedded shape, tests and benchmarks.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
RUNS   ?= runs
MESHES ?= ../shared/meshes

.PHONY: setup demo test lint bench bench-fields bench-operators table1 clean

## setup: create .venv with the CPU build of torch 2.13.0 and hnf (editable) + test tools
setup:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'

## demo: the main job on the built-in torus (no download, no shared file): train a
## field, then autodiff vs polynomial-fit normals (errors against the exact torus) and
## mean curvature
demo:
	HNF=$(BIN)/hnf bash examples/quickstart.sh $(RUNS)/quickstart

## test: the whole test suite (what CI runs)
test:
	$(BIN)/python -m pytest -q

lint:
	$(BIN)/ruff check hnf_cli tests benchmarks examples

## bench: speed measurements (results under benchmarks/results/); bench-operators needs
## a bunny checkpoint (make runs/bunny.ckpt) and ../shared/meshes
bench: bench-fields

bench-fields:
	$(BIN)/python benchmarks/bench_fields.py

bench-operators: $(RUNS)/bunny.ckpt
	$(BIN)/python benchmarks/operator_accuracy.py --checkpoint $(RUNS)/bunny.ckpt --mesh $(MESHES)/bunny.obj
	$(BIN)/python benchmarks/operator_speed.py --checkpoint $(RUNS)/bunny.ckpt --mesh $(MESHES)/bunny.obj

$(RUNS)/bunny.ckpt: $(MESHES)/bunny.obj
	@mkdir -p $(RUNS)
	$(BIN)/hnf train $< -o $@ --force

## table1: the paper's Table 1 on every mesh in $(MESHES) (trains what is missing)
##   make table1 MESHES=../shared/meshes ARCH=ngp        light settings (about an hour on 2 CPU cores)
##   make table1 FULL=1                                  the paper's settings (hours per shape here)
##   safe under make -j2; add THREADS=1 so two jobs do not oversubscribe the cores
ARCH    ?= ngp
FULL    ?=
THREADS ?=
HNF     := $(if $(THREADS),OMP_NUM_THREADS=$(THREADS) ,)$(BIN)/hnf
SHAPES  := $(basename $(notdir $(wildcard $(MESHES)/*.obj)))
T1      := $(RUNS)/table1-$(ARCH)$(if $(FULL),-full,)
ifeq ($(FULL),1)
TRAIN_OPTS := --steps 10000
SWEEP_OPTS := --eval-points 16384 --fine 20
AUX_SWEEP  := --eval-points 16384 --fine 20
EVAL_OPTS  := --eval-points 262144 --mc-resolution 256
else
TRAIN_OPTS :=
SWEEP_OPTS := --eval-points 2048 --fine 8
AUX_SWEEP  := --eval-points 1024 --fine 0
EVAL_OPTS  := --eval-points 8192 --mc-resolution 128
endif

table1: $(T1)/table1.md

# keep trained fields: make would otherwise delete them as intermediate files
.PRECIOUS: $(T1)/%.ckpt

$(T1)/table1.md: $(SHAPES:%=$(T1)/%.eval.json)
	$(BIN)/python -m hnf_cli.evaluation.tables table1 $@ $^

$(T1)/%.ckpt: $(MESHES)/%.obj
	@mkdir -p $(T1)
	$(HNF) train $< -o $@ --arch $(ARCH) $(TRAIN_OPTS) --force --quiet --json > $(T1)/$*.train.json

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

clean:
	rm -rf $(RUNS) benchmarks/results .pytest_cache

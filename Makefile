# All targets do their own set-up (idempotent): system packages, then .venv/.
PY := .venv/bin/python
PIP := .venv/bin/pip
STAMP := .venv/.stamp-installed

export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup lint test test-fast demo demo-maniskill bench clean-demo

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade "pip>=24" setuptools wheel
	$(PIP) install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

lint: setup
	$(PY) -m ruff check .

# The whole suite (the README's test command); lint first, it takes a second. Two pytest-xdist workers, each test
# file whole in one of them (its module fixtures built once), one compute thread per process (tests/conftest.py):
# run one after the other, the tests keep 1 of the 2 cores busy on average (measured: 98 % CPU over 48 min).
# pytest runs on tcmalloc, as every training does (stamp_ms/cpu_allocator.py).
TEST_WORKERS ?= 2
ON_TCMALLOC := $(PY) -m stamp_ms.cpu_allocator
test: setup lint
	$(ON_TCMALLOC) $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=20 tests

# The edit loop: everything not marked slow.
test-fast: setup
	$(ON_TCMALLOC) $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow" --durations=10 tests

# The whole pipeline on 2 CPU cores in about 10 minutes: collect, train a tiny STAMP at its defaults (the online
# teacher at Δt 0.1, no inpainting: docs/results/stamp-diagnosis.md), evaluate 20 episodes in 2 worker processes,
# write the report.
# The demo keeps stretches of 16 windows: about half the CPU time per step of the default 4, which learns more per
# step (docs/stretch-study.md).
DEMO := runs/demo
demo: setup
	$(PY) datagen/collect.py --suite metaworld --task button-press --episodes 10 --workers 2 --out $(DEMO)/button-press.h5
	$(PY) datagen/inspect_dataset.py $(DEMO)/button-press.h5 --render $(DEMO)/button-press.png
	$(PY) train/run.py --data $(DEMO)/button-press.h5 --policy stamp --preset tiny --steps 500 --batch-size 64 --stretch 16 \
	    --lr 2e-3 --warmup-steps 50 --eval-every 6 --rollout-episodes 10 --rollout-envs 2 \
	    --final-episodes 0 --out $(DEMO)/stamp $(if $(wildcard $(DEMO)/stamp/latest.pt),--resume)
	$(PY) train/eval.py --ckpt $(DEMO)/stamp/latest.pt --episodes 20 --num-envs 2 --seed 0 \
	    --video $(DEMO)/videos --video-episodes 3 --json $(DEMO)/eval.json
	@echo "report: $(DEMO)/eval.json, $(DEMO)/stamp/learning_curve.png, $(DEMO)/stamp/results.json, $(DEMO)/videos/"

# ManiSkill end to end on 2 CPU cores: collect 30 motion-planned PushCube demos, train the tiny STAMP with the demo's
# settings above for 1000 steps (held-out action error every 5 epochs, no rollouts while training), then evaluate 20
# episodes in 2 worker processes: success_once and success_at_end, videos from the 512-px render camera.
DEMO_MS := runs/demo-maniskill
demo-maniskill: setup
	$(PY) datagen/collect.py --suite maniskill --task PushCube-v1 --episodes 30 --workers 2 --out $(DEMO_MS)/push-cube.h5
	$(PY) datagen/inspect_dataset.py $(DEMO_MS)/push-cube.h5 --render $(DEMO_MS)/push-cube.png
	$(PY) train/run.py --data $(DEMO_MS)/push-cube.h5 --policy stamp --preset tiny --steps 1000 --batch-size 64 --stretch 16 \
	    --lr 2e-3 --warmup-steps 50 --eval-every 5 --rollout-episodes 0 \
	    --final-episodes 0 --out $(DEMO_MS)/stamp $(if $(wildcard $(DEMO_MS)/stamp/latest.pt),--resume)
	$(PY) train/eval.py --ckpt $(DEMO_MS)/stamp/latest.pt --episodes 20 --num-envs 2 --seed 0 \
	    --video $(DEMO_MS)/videos --video-episodes 3 --json $(DEMO_MS)/eval.json
	@echo "report: $(DEMO_MS)/eval.json, $(DEMO_MS)/stamp/learning_curve.png, $(DEMO_MS)/stamp/results.json, $(DEMO_MS)/videos/"

bench: setup
	$(PY) bench/collect_speed.py --json runs/bench/datagen.json

clean-demo:
	rm -rf runs/demo runs/demo-maniskill

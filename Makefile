# All targets do their own set-up (idempotent): system packages, then .venv/.
PY := .venv/bin/python
PIP := .venv/bin/pip
STAMP := .venv/.stamp-installed

export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test demo bench clean-demo

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/setup_system.sh
	bash scripts/setup_system.sh
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade "pip>=24" setuptools wheel
	$(PIP) install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q tests

demo: setup
	$(PY) datagen/collect.py --suite metaworld --task button-press --episodes 10 --workers 2 --out runs/demo/button-press.h5
	$(PY) datagen/inspect.py runs/demo/button-press.h5 --render runs/demo/button-press.png
	$(PY) train/run.py --data runs/demo/button-press.h5 --policy stamp --preset tiny --steps 150 --batch-size 64 \
	    --lr 1e-3 --eval-every 0 --out runs/demo/stamp $(if $(wildcard runs/demo/stamp/latest.pt),--resume)

bench: setup
	$(PY) bench/datagen.py --json runs/bench/datagen.json

clean-demo:
	rm -rf runs/demo

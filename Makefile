# mjcbf: `make demo` and `make test` are the README's quick start; both set up what they need.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
GL_STAMP := $(VENV)/.stamp-gl
# dev: tests and lint; ray: the Ray backend of `mjcbf bench violations` (tested);
# rl: Stable-Baselines3 and torch for `mjcbf bench rl` (tested);
# peers: the alternatives `mjcbf bench speed` compares with (cvxpy, cbfpy + JAX), for `make bench`
# (the comparison itself is benchmarks/speed_peers.py, not part of the installed package);
# docs: mkdocs-material and mkdocstrings, for `make docs`.
EXTRAS ?= dev,ray,rl,docs
STAMP = $(VENV)/.stamp-install-$(EXTRAS)

.PHONY: setup gl demo test lint docs wheel-check bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

# Headless GL for mujoco.Renderer: EGL (Mesa, software llvmpipe) and OSMesa as the fallback.
$(GL_STAMP): | $(PY)
	@if ldconfig -p | grep -q 'libEGL.so.1' && ldconfig -p | grep -q 'libEGL_mesa.so.0' \
	   && ldconfig -p | grep -q 'libOSMesa.so'; then \
	  echo "headless GL libraries present"; \
	elif [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	  echo "installing headless GL libraries (libegl1, libegl-mesa0, libgl1-mesa-dri, libosmesa6)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	    libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libosmesa6 >/dev/null; \
	else \
	  echo "warning: cannot install headless GL libraries (need root and apt-get); rendering may be unavailable"; \
	fi
	touch $@

setup: $(STAMP) $(GL_STAMP)

demo: setup
	$(PY) -m mjcbf.cli demo --out out --force

lint: setup
	$(VENV)/bin/ruff check mjcbf tests benchmarks docs/hooks.py
	$(VENV)/bin/ruff format --check mjcbf tests benchmarks docs/hooks.py
	$(VENV)/bin/mypy

# The docs site (mkdocs.yml, docs/) into site/; strict: a warning fails the build.
docs: setup
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

test: setup lint docs wheel-check
	$(PY) -m pytest

# The sdist and wheel from `python -m build`, the wheel installed alone (dependencies from PyPI)
# into a fresh venv and run from a folder outside the checkout: the README's first example
# (tests/wheel_smoke.py reads it from README.md) and a 1 s `mjcbf simulate` without video.
# All of it in a temporary folder, removed at the end.
wheel-check: setup
	@set -euo pipefail; root="$$PWD"; tmp="$$(mktemp -d)"; trap 'rm -rf "$$tmp"' EXIT; \
	echo "wheel-check: building the sdist and the wheel"; \
	$(PY) -m build --outdir "$$tmp/dist" . >"$$tmp/build.log" 2>&1 \
	  || { cat "$$tmp/build.log"; exit 1; }; \
	echo "wheel-check: $$(cd "$$tmp/dist" && echo *) built; installing the wheel in a fresh venv"; \
	$(PYTHON) -m venv "$$tmp/venv"; \
	"$$tmp/venv/bin/python" -m pip install --quiet "$$tmp"/dist/*.whl; \
	cd "$$tmp"; \
	"$$tmp/venv/bin/python" -I "$$root/tests/wheel_smoke.py" "$$root/README.md"; \
	"$$tmp/venv/bin/mjcbf" simulate --duration 1 --no-video --quiet --out "$$tmp/simulate"; \
	test -s "$$tmp/simulate/summary.json"; \
	echo "wheel-check: passed"

# Rewrites the committed results, each folder named (without --out a bench writes a fresh
# out/bench/<name>-<time> and refuses a non-empty --out unless --force; the RL sweeps resume
# instead, training only the runs their folder lacks).
bench: EXTRAS = dev,ray,rl,peers
bench: setup
	$(PY) -m mjcbf.cli bench speed --force --out benchmarks/results/speed
	$(PY) -m mjcbf.cli bench violations --force --out benchmarks/results/violations
	$(PY) -m mjcbf.cli bench violations --suite certified --envs reacher arm --periods 5 10 20 \
	  --force --out benchmarks/results/certified
	$(PY) -m mjcbf.cli bench violations --suite certified --envs arm --periods 1 \
	  --force --out benchmarks/results/certified-1ms
	$(PY) -m mjcbf.cli bench rl --env mjcbf/TwoLinkArmReach-v1 --seeds 5 --workers 2 \
	  --out benchmarks/results/rl
	$(PY) -m mjcbf.cli bench rl --env mjcbf/Arm7Reach-v0 --seeds 3 --timesteps 100000 \
	  --workers 2 --out benchmarks/results/rl-arm7
	$(PY) -m mjcbf.cli bench rl --seeds 2 --methods ppo+filter --train-on applied --workers 2 \
	  --out benchmarks/results/rl-variants/applied
	$(PY) -m mjcbf.cli bench rl --seeds 2 --methods ppo+filter --correction-penalty 0.5 \
	  --workers 2 --out benchmarks/results/rl-variants/penalty
	$(PY) -m mjcbf.cli bench rl --seeds 2 --methods ppo+filter --time-headway 0.1 --alpha 20 \
	  --workers 2 --out benchmarks/results/rl-variants/tau0.1
	$(PY) -m mjcbf.cli bench rl --seeds 2 --methods ppo-lag --lagrange-lr 0.01 --workers 2 \
	  --out benchmarks/results/rl-variants/lag-lr0.01
	$(PY) -m mjcbf.cli bench rl --seeds 2 --methods ppo-lag --lagrange-lr 0.2 --workers 2 \
	  --out benchmarks/results/rl-variants/lag-lr0.2
	$(PY) -m mjcbf.cli bench rl --seeds 5 --methods ppo --timesteps 300000 --workers 2 \
	  --out benchmarks/results/rl-budget
	$(PY) -m mjcbf.cli bench rl --seeds 5 --timesteps 1000000 --workers 2 \
	  --out benchmarks/results/rl-budget-1m
	$(PY) -m mjcbf.cli bench violations --suite wholebody --env mjcbf/Arm7-v0 --robot link1 \
	  --obstacle obstacle --episodes 1000 --duration 2 --force --out benchmarks/results/wholebody
	$(PY) -m mjcbf.cli bench violations --suite wholebody --env mjcbf/Arm7-v0 --robot link1 \
	  --obstacle obstacle --self-collision --joint-limits --episodes 1000 --duration 2 --force \
	  --out benchmarks/results/wholebody-self-limits
	$(PY) -m mjcbf.cli bench soak --steps 1000000 --arm7-fraction 0.2 --episode-steps 2000 \
	  --render-every 10 --rss-every 1000 --seed 0 --force --out benchmarks/results/soak

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache

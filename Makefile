# omp-bench: `make demo` sets up and runs a small real benchmark job; `make test` runs the tests.
PYTHON ?= python3
VENV ?= .venv
# CPU build by default; CUDA users: make install TORCH_SPEC="torch==2.13.0 --index-url <their CUDA wheel index>"
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: install sysdeps demo test test-fast test-cluster test-mutants bench bench-demo-job gpu-check clean

install: $(VENV)/.installed

# Headless MuJoCo rendering needs EGL and Mesa's drivers (software rendering without a GPU); the results site's
# browser test (tests/report/test_site.py) needs Debian's chromium and its matching chromedriver.
SYSDEPS := libegl1 libgl1-mesa-dri chromium chromium-driver
sysdeps:
	@if command -v dpkg >/dev/null && ! dpkg -s $(SYSDEPS) >/dev/null 2>&1; then \
	  echo "installing EGL / Mesa for headless MuJoCo rendering, chromium for the results site's test"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(SYSDEPS) >/dev/null; \
	fi

$(VENV)/.installed: pyproject.toml
	$(MAKE) sysdeps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_SPEC)
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

# A real small benchmark job (3-5 min on a 2-core CPU after set-up, README): expert demos on Meta-World
# drawer-close, OMP-DDE trained with the quick profile for 25 epochs, evaluated on 20 seeded episodes.
demo: install
	$(BIN)/omp-bench run --tasks metaworld-drawer-close --methods omp-dde --seeds 0 --profile quick \
	  --set train.epochs=25 --set eval.video_episodes=2 --experiment demo
	$(BIN)/omp-bench table --experiment demo --per-task --score last

# Both profilers, the train-step and du/dt comparisons (du/dt also on the paper network, where its goals are
# set: about 2 minutes), evaluation before/after observing only the window and in parallel (20 quick episodes),
# where an evaluation step's time goes, demo generation on 2 processes against serial (about 6 minutes), an
# evaluation worker's start-up, the whole reeval command on 2 workers vs 1 (a smoke run trained first) and the
# paper sweep's dry run -> results/bench/*.md
bench: install
	$(BIN)/omp-bench bench memory --methods omp-jvp,omp-dde,mp1 --task adroit-hammer --horizons 4,16 \
	  --points 512,1024 --batch 16 --profile quick --out results/bench/memory.json
	$(BIN)/omp-bench bench latency --methods all --profile quick --calls 30 --out results/bench/latency.json
	$(BIN)/omp-bench bench train-step --profiles quick --batch 64 --points 256 --out results/bench/train_step.md
	$(BIN)/omp-bench bench derivatives --profile paper --batch 16 --points 512 --rounds 6 \
	  --out results/bench/derivatives.md
	$(BIN)/omp-bench bench derivatives --profile quick --batch 16 --points 512 --rounds 10 \
	  --out results/bench/derivatives_quick.md
	$(BIN)/omp-bench bench eval-workers --profile quick --workers 2 --episodes 20 --rounds 3 \
	  --out results/bench/eval_workers.md
	$(BIN)/omp-bench bench eval-step --task metaworld-reach --profile quick --episodes 2 --out results/bench/eval_step.md
	$(BIN)/omp-bench bench demos --task metaworld-drawer-close --profile quick --workers 2 --rounds 3 \
	  --out results/bench/demos.md
	$(BIN)/omp-bench bench startup --profile quick --rounds 5 --out results/bench/startup.md
	$(BIN)/omp-bench bench reeval-workers --episodes 40 --workers 2 --rounds 3 --out results/bench/reeval_workers.md
	$(BIN)/omp-bench bench dry-run --rounds 5 --out results/bench/dry_run.md

# make demo's job here against the same job at BASELINE (a commit: by default de4d612, the last before issue 23's
# speed work), checked out with its own venv under .bench-baseline/ (git worktree), in 3 interleaved rounds: about
# 25 minutes on a 2-core CPU, apart from `make bench` for that -> results/bench/demo_job.md
BASELINE ?= de4d612
bench-demo-job: install
	test -d .bench-baseline/$(BASELINE) || git worktree add --detach .bench-baseline/$(BASELINE) $(BASELINE)
	$(MAKE) -C .bench-baseline/$(BASELINE) install
	$(BIN)/omp-bench bench demo-job --baseline .bench-baseline/$(BASELINE) --rounds 3 --out results/bench/demo_job.md

# The first thing to run on a lab's GPU machine: one row per check, each in a fresh process, met / not met
# (paper-profile steps per method in fp32 and bf16, a killed-and-resumed run, host syncs per step, the EGL device a
# run renders on, DDE's du/dt under real TF32 and bf16, disk per run, latency, du/dt speed) ->
# results/bench/gpu_check.md; exit 1 if a row is not met. Without CUDA: the CPU rows at the smoke size.
gpu-check: install
	$(BIN)/python -m omp_bench.bench.gpu_check --out results/bench/gpu_check.md

# -rs: every skipped test says why (on a CPU machine only the CUDA-only ones should; the cluster tests run in test-cluster)
# The tests run on one pytest-xdist worker per core (at most 4: the paper-size test alone holds 10 GB), each test
# process on one thread (tests/conftest.py), so the workers fill the cores without oversubscribing them.
TEST_WORKERS ?= $(shell $(PYTHON) -c "import os; print(min(len(os.sched_getaffinity(0)), 4))")

test: install
	$(BIN)/python -m pytest -q -rs -n $(TEST_WORKERS)

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow" -n $(TEST_WORKERS)

# Can the tests fail? Each mutant of tests/mutants/mutants.toml (a small patch of real code) is applied to a temporary
# copy of the repository and the tests that own that code run there: killed or survived, exit 1 if one survives.
# Not part of `make test`; several minutes (each killed mutant's tests also run once unpatched). docs/testing.md.
test-mutants: install
	$(BIN)/python tests/mutants/run.py

# The sweep against a real one-node Slurm (Debian's packages, installed when missing; needs root) and a real Ray
# cluster: .ci/slurm-one-node starts munged, slurmctld and slurmd in a temporary folder, runs the tests, and takes
# every daemon down again, also when a test fails. A few minutes on 2 cores.
test-cluster: install
	.ci/slurm-one-node run -- sh -c 'OMP_BENCH_CLUSTER_TESTS=1 exec $(BIN)/python -m pytest -q -p no:cacheprovider \
	  --basetemp="$$SLURM_ONE_NODE_DIR/pytest" tests/cluster'

clean:
	rm -rf results/runs results/tables results/bench

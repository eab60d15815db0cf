# The two commands a new user needs (see README.md):
#   make demo   install if needed, then run one full multi-node episode with the default policy
#   make test   install if needed, then run the whole test suite
# make demo DEMO_BAGS=DIR puts the demo's bag into DIR (default: the checkout's bags/).
SHELL := /bin/bash
DEMO_BAGS ?= bags

.PHONY: install demo test test-fast bench clean

install:
	bash ros_ws/setup.sh

demo: install
	source ros_ws/env.sh && DEMO_BAGS='$(DEMO_BAGS)' bash scripts/demo.sh

# The suite runs in one pytest process. PYTEST_WORKERS=2 runs two pytest-xdist workers, one
# test file each at a time (module fixtures stay shared; every test has a ROS domain of its
# own): about 5-8 % faster on 2 cores, since the suite is CPU-bound, and not the default: in
# one of three clean-clone runs (2026-12-23) a live collector test hung in its worker
# (docs/performance.md). --durations: the slowest tests are listed.
PYTEST_WORKERS ?= 0
XDIST = $(if $(filter 0,$(PYTEST_WORKERS)),-p no:xdist,-n $(PYTEST_WORKERS) --dist loadfile)

test: install
	source ros_ws/env.sh && python -m pytest $(XDIST) --durations=25 $(PYTEST_ARGS)

# everything except the slow end-to-end and training runs, for quick iterations
test-fast: install
	source ros_ws/env.sh && python -m pytest $(XDIST) -m "not slow" $(PYTEST_ARGS)

bench: install
	source ros_ws/env.sh && for b in benchmarks/bench_*.py; do echo "== $$b"; python "$$b" || exit 1; done

clean:
	rm -rf ros_ws/build ros_ws/install ros_ws/log

# Fresh machine: `make demo` sets up and runs the main job; `make test` sets up and runs the tests.
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: setup test test-fast test-latest constraints demo bench study

$(PY): pyproject.toml scripts/setup.sh scripts/constraints.txt
	bash scripts/setup.sh
	@touch $(PY)

setup: $(PY)

test: $(PY)
	$(PY) -m pytest tests

test-fast: $(PY)  # the tier to run while working: everything not marked slow (about 90 s)
	$(PY) -m pytest tests -m "not slow"

# The suite on the newest versions pyproject.toml allows (no constraints), in its own venv, so that
# a dependency's new release shows up here before a user meets it.
test-latest:
	VENV=.venv-latest CONSTRAINTS= bash scripts/setup.sh
	.venv-latest/bin/python -m pytest tests

# Write the tested set (scripts/constraints.txt) from .venv after the suite passed in it.
constraints: $(PY)
	{ sed -n '1,3p' scripts/constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -v '^robomimic==' | sed 's/^torch==2.13.0+.*/torch==2.13.0/'; } > scripts/constraints.txt.new
	mv scripts/constraints.txt.new scripts/constraints.txt

demo: $(PY)
	bash scripts/demo.sh

bench: $(PY)
	for f in $(filter-out bench/ae_object_error.py bench/action_error.py bench/object_position_probe.py bench/rollout_trace.py bench/image_policy.py bench/kill_points.py bench/waypoint_drift.py bench/state_height.py bench/pathway_only.py bench/dense_heads.py bench/keypoint_maps.py bench/pour_replay.py,$(wildcard bench/*.py)); do echo "== $$f"; $(PY) $$f; done  # ae_object_error, action_error and rollout_trace, waypoint_drift and state_height need a trained run, object_position_probe a dataset, image_policy a dataset (about an hour); kill_points (about 25 min) runs alone; pathway_only a dataset; dense_heads, keypoint_maps and pour_replay a trained run

study: $(PY)
	$(VENV)/bin/geosem study

# Set-up on a fresh machine is part of each target: .venv is created when missing and the
# project is installed into it with its test extras.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: sim test fuzz lint bench figures config-docs clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job: the closed-loop simulation on the embedded default config (configs/sim.toml).
sim: $(STAMP)
	$(BIN)/endoservo sim

test: $(STAMP)
	$(BIN)/ruff check servo drivers estimator tests docs/examples
	$(BIN)/python -m mypy
	$(BIN)/python -m pytest -q

# The property tests on fresh random draws, FUZZ_ROUNDS times (the suite's draw is fixed).
FUZZ_ROUNDS ?= 10
fuzz: $(STAMP)
	for i in $$(seq $(FUZZ_ROUNDS)); do \
		HYPOTHESIS_PROFILE=explore $(BIN)/python -m pytest -q -x $$(grep -rl '@given' tests) \
			|| exit 1; done

bench: $(STAMP)
	$(BIN)/endoservo bench estimator
	$(BIN)/endoservo bench images
	$(BIN)/endoservo bench can
	$(BIN)/endoservo bench servo
	$(BIN)/endoservo bench calibration

# The README's pictures: the annotated endoscope view and the tracking plot of the main job.
figures: $(STAMP)
	$(BIN)/endoservo sim --quiet --out out/sim
	mkdir -p .github/readme
	cp out/sim/view.png out/sim/tip_left.png .github/readme/

# configs/README.md's key tables, made again from the keys' declarations (a test checks them).
config-docs: $(STAMP)
	$(BIN)/python -m servo.config.reference configs/README.md

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache

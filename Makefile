# Developer entry points. The virtual environment lives in .venv; nothing is installed globally.
#   make test    install (first time, or after pyproject.toml changes) and run the test suite
#   make demo    a small real run of the oracle on hammer, push and reach, and of the shipped KETO
#                models on non-hammers; results and a keypoint picture in out/
#   make bench   time episodes per task (one core) and print where the time goes
#   make lint    ruff (rules E, F, W, I, B, UP; configured in pyproject.toml)

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv install test demo bench lint

venv install: $(STAMP)

# the stamp is rebuilt when the dependencies change; an editable install picks up source edits by itself
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[test,ray,lerobot,video,lint]"
	touch $@

test: $(STAMP)
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

demo: $(STAMP)
	mkdir -p out
	$(BIN)/keto evaluate --task hammer --policy oracle --tools test/hammer --episodes 10 --workers 2 --json out/demo-hammer.json
	$(BIN)/keto evaluate --task push --policy oracle --tools test/hammer --episodes 5 --workers 2 --json out/demo-push.json
	$(BIN)/keto evaluate --task reach --policy oracle --tools test/hammer --episodes 5 --workers 2 --json out/demo-reach.json
	$(BIN)/keto evaluate --task hammer --policy keto --tools test/other --episodes 10 --workers 2 --json out/demo-keto-hammer.json
	$(BIN)/keto render --task reach --policy keto --tools test/other --seed 6 --out out/demo-keto-reach.png

bench: $(STAMP)
	$(BIN)/keto bench --task hammer --episodes 20
	$(BIN)/keto bench --task push --episodes 20
	$(BIN)/keto bench --task reach --episodes 20

# The two commands of the README. Both set up .venv first (scripts/bootstrap.sh).
.PHONY: demo test lint setup

setup:
	bash scripts/bootstrap.sh

demo: setup
	.venv/bin/recon demo --out runs/demo

test: setup
	.venv/bin/python -m pytest

lint: setup
	.venv/bin/ruff check recon tests pipelines
	.venv/bin/ruff format --check recon tests pipelines

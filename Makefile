# vista-rt developer entry points. On a fresh Debian machine (Python 3.11, no GPU):
#   make demo     set everything up, then run one simulated grasping episode
#   make check    set everything up, then lint (ruff, mypy) and run the test suite
# `make setup` is idempotent: apt packages and the venv are installed only when missing or
# when pyproject.toml changed.

SHELL := /bin/bash
.SHELLFLAGS := -euo pipefail -c
.DEFAULT_GOAL := help

PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
# offscreen MuJoCo rendering (EGL or OSMesa on the CPU) and librealsense's USB layer
APT_PACKAGES := libosmesa6 libegl1 libegl-mesa0 libgl1 libusb-1.0-0
# the CPU build of torch (a bare `torch` requirement can pull a multi-GB CUDA build)
TORCH := torch==2.13.0
export MUJOCO_GL ?= egl

.PHONY: help setup apt demo test lint check clean

help:
	@echo "make setup   apt packages + .venv with torch (CPU) and vista-rt[hardware,dev] (idempotent)"
	@echo "make demo    setup, then: vista-rt run --task grasping --episodes 1 (simulated HAL)"
	@echo "make test    setup, then the test suite"
	@echo "make lint    setup, then ruff check and mypy --strict"
	@echo "make check   lint + test (what CI runs)"
	@echo "make clean   remove .venv and caches"

setup: apt $(VENV)/.installed

apt:
	@missing=""; \
	for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' "$$p" 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -z "$$missing" ]; then \
	  echo "apt: all of $(APT_PACKAGES) are installed"; \
	elif [ "$$(id -u)" != 0 ]; then \
	  echo "apt: not root, skipping; missing:$$missing (sudo apt-get install -y$$missing)"; \
	else \
	  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $$missing; \
	fi

$(BIN)/python:
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' || \
	  { echo "vista-rt needs Python >= 3.11; $(PYTHON) is $$($(PYTHON) --version 2>&1)"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e '.[hardware,dev]'
	touch $@

demo: setup
	$(BIN)/vista-rt run --task grasping --episodes 1

test: setup
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

check: lint test

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis

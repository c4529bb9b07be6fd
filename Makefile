# `make run` and `make test` are the whole set-up on a fresh machine: they make
# .venv from the pinned requirements.txt (and check the one system library) first.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
# inside .venv, so removing .venv also forgets that it was installed
STAMP := $(VENV)/.installed.stamp
DEFAULT_CONFIG := config/config.yaml
CONFIG ?= $(DEFAULT_CONFIG)
# another config replaces the default one instead of being merged over it
CONFIG_ARGS := --configfile $(CONFIG) $(if $(filter-out $(DEFAULT_CONFIG),$(CONFIG)),--replace-workflow-config)

.PHONY: run test bench lint sysdeps

run: sysdeps $(STAMP)
	$(BIN)/snakemake --cores 2 $(CONFIG_ARGS)

# two workers, a file each (its module fixtures, e.g. one Snakemake run, stay on one worker):
# alone the suite kept 1.2 of the 2 cores busy
test: sysdeps $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile tests

bench: sysdeps $(STAMP)
	@set -e; for f in bench/*.py; do \
		[ -e "$$f" ] || continue; \
		echo "== $$f"; $(BIN)/python "$$f"; \
	done

lint: $(STAMP)
	$(BIN)/snakemake --lint

# A changed lock or package definition reinstalls into the existing venv.
$(STAMP): requirements.txt pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -r requirements.txt
	$(BIN)/python -m pip install -e . --no-deps
	touch $@

# open3d's wheel links libusb-1.0.so.0, which pip cannot provide.
# (ldconfig lives in sbin, which is not on a normal user's PATH.)
sysdeps:
	@if ! PATH="$$PATH:/usr/sbin:/sbin" ldconfig -p | grep -q libusb-1.0; then \
		if [ "$$(id -u)" = 0 ]; then \
			apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y libusb-1.0-0; \
		else \
			echo "Missing system library libusb-1.0 (needed by open3d). Install it with:"; \
			echo "    sudo apt-get update && sudo apt-get install -y libusb-1.0-0"; \
			exit 1; \
		fi; \
	fi

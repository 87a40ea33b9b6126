# Quick start on a fresh Debian machine with Python 3.11+:  make demo   /   make test
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# The numba cache lives in the checkout so a second run starts warm (docs/filter.md).
export NUMBA_CACHE_DIR ?= $(CURDIR)/.venv/numba-cache
# Debian packages are installed as root, or through sudo for a normal user.
APT    := $(shell [ "$$(id -u)" = 0 ] || echo sudo) apt-get

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml clients/python/pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || \
	  { echo "xrloc needs Python 3.11 or newer (found $$($(PYTHON) --version))"; exit 1; }
	@$(PYTHON) -m venv $(VENV) 2>/dev/null || { \
	  echo "python venv module missing: installing python3-venv"; \
	  $(APT) update -qq && $(APT) install -y -qq python3-venv && $(PYTHON) -m venv $(VENV); }
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	$(BIN)/python -m pip install -q -e clients/python   # the stream client the tests and benches use
	@touch $@

demo: $(STAMP)
	$(BIN)/xrloc demo

test: $(STAMP)
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || { \
	  echo "headless Chromium missing (viewer tests): installing Debian's chromium"; \
	  $(APT) update -qq && $(APT) install -y -qq chromium; }
	@command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ] || { \
	  echo "mosquitto missing (MQTT and hub tests start their own on a free port): installing Debian's mosquitto"; \
	  $(APT) update -qq && $(APT) install -y -qq mosquitto; }
	@$(MAKE) -s -C clients/unity mono   # Mono for the C# client's test (run by the suite)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info

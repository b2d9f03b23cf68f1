# Quick start:  make demo   (venv + install + detect on the bundled mOSD frames)
#               make test   (venv + install + pytest, everything)
#               make quick  (the tests not marked slow: about a minute)
# All three install every extra (training, synthesis, bench, ROS bags, RealSense, Rerun, PyBullet sim); a robot needs only `pip install .`
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out
# shared objects open3d loads (tools/check_syslibs.py names the apt packages); checked before anything is built
OPEN3D_LIBS ?= libusb-1.0.so.0 libGL.so.1 libgomp.so.1

.PHONY: demo test quick install bench clean syslibs

syslibs:
	@$(PY) tools/check_syslibs.py $(OPEN3D_LIBS)

$(BIN)/geomdet: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[all,test]"
	touch $(BIN)/geomdet

install: $(BIN)/geomdet

demo: syslibs install
	mkdir -p $(OUT)
	$(BIN)/geomdet detect --color geomdet/data/mosd/learn0-color.png --depth geomdet/data/mosd/learn0-depth.png \
	    --camera geomdet/data/mosd/camera.json --json $(OUT)/learn0.json --labels $(OUT)/learn0-labels.png \
	    --overlay $(OUT)/learn0-overlay.png
	@echo "wrote $(OUT)/learn0.json, $(OUT)/learn0-overlay.png, $(OUT)/learn0-labels.png"

test: syslibs install
	$(BIN)/python -m pytest tests

quick: syslibs install
	$(BIN)/python -m pytest -m "not slow" tests

bench: install
	$(BIN)/geomdet bench

clean:
	rm -rf $(VENV) $(OUT) *.egg-info

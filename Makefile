# npslam: every target creates .venv when needed; nothing else is needed on a fresh machine.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SHARED ?= ../shared/data

.PHONY: install run test lint bench reproduce-sim reproduce-paper reproduce-office reproduce-cabinet reproduce-kitchen reproduce-tum-boxes reproduce-mismatch reproduce-mismatch-quick clean

$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing libusb-1.0-0 (open3d needs it)"; \
	    (apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || (apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null)); \
	  else echo "open3d needs libusb-1.0: run  sudo apt-get install -y libusb-1.0-0"; fi; \
	fi
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,rgbd]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/npslam run --out runs/latest --force

# npslam's bytecode, as Python caches it on a first run (pip does it for an installed package); a shell with
# PYTHONDONTWRITEBYTECODE set would otherwise compile every module in every `npslam` process (0.1 s)
BYTECODE := $(PY) -m compileall -q npslam_cli >/dev/null

# two test processes (pytest-xdist), each test file on one of them (its module fixtures made once)
test: $(STAMP)
	$(BYTECODE)
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check npslam_cli tests benchmarks
	$(VENV)/bin/mypy

bench: $(STAMP)
	$(BYTECODE)
	$(PY) -m pytest -q benchmarks --benchmark-only

# seed 0 through every stage (report under runs/reproduce-sim/seed0/report), then the sweep of every method over
# 10 seeds of the presets paper, hard, aliasing and tiles (K=10) on Dask (examples/reproduce-sim.yaml): tables,
# acceptance summaries, runs/reproduce-sim/sweep/{cells.parquet,report/index.html}; a rerun reuses finished cells
reproduce-sim: $(STAMP)
	$(VENV)/bin/npslam run --out runs/reproduce-sim/seed0 --methods ol,r-slam,nn,mu2016,np-graph,oracle --force
	$(VENV)/bin/npslam sweep examples/reproduce-sim.yaml --out runs/reproduce-sim/sweep

# the authors' simulation (../shared/data/mu2016_simulation, preset mu2016): the sweep of seeds 0-9
# (examples/reproduce-paper.yaml), and a full run with report.html for seeds 0-2 (runs/reproduce-paper/seedN/report)
reproduce-paper: $(STAMP)
	$(VENV)/bin/npslam sweep examples/reproduce-paper.yaml --out runs/reproduce-paper/sweep
	for s in 0 1 2; do $(VENV)/bin/npslam run --out runs/reproduce-paper/seed$$s --preset mu2016 --seed $$s --force || exit 1; done

# logs that lie about their noise (examples/mismatch.yaml: 11 true/stated settings x every preset, np-graph / oracle /
# ol, 1,485 cells on Dask), then the acceptance table of docs/reproductions.md's "Noise that is not what the log says"
reproduce-mismatch: $(STAMP)
	$(VENV)/bin/npslam sweep examples/mismatch.yaml --out runs/reproduce-mismatch
	$(PY) -m npslam_cli.mismatch runs/reproduce-mismatch/cells.parquet --markdown

# the same on seeds 0-1 (tiles: seed 0), 297 cells: docs/reproductions.md's table
reproduce-mismatch-quick: $(STAMP)
	$(VENV)/bin/npslam sweep examples/mismatch-quick.yaml --out runs/reproduce-mismatch-quick
	$(PY) -m npslam_cli.mismatch runs/reproduce-mismatch-quick/cells.parquet --markdown

# the authors' Stata office log (no ground truth: the metrics that need none); report under runs/reproduce-office/report
reproduce-office: $(STAMP)
	$(VENV)/bin/npslam run $(SHARED)/mu2016_stata_objects --out runs/reproduce-office --methods ol,r-slam,mu2016,np-graph --force

# TUM fr3/cabinet keyframes: detect-ingest (RGB-D odometry, the surveyed cuboid as the true object) -> fbf-init ->
# optimize (each method) -> report.
# Hard label counts: YOLOv2's scores at its 0.15 threshold are not probabilities (see docs/reproductions.md).
CAB := $(SHARED)/tum_fr3_cabinet_cubeslam
CAB_OUT := runs/reproduce-cabinet
CAB_SET := --set optimize.soft_counts=false
reproduce-cabinet: $(STAMP)
	$(VENV)/bin/npslam detect-ingest $(CAB) $(CAB_OUT)/log --intrinsics tum-fr3 --label cabinet \
	  --groundtruth $(CAB)/truth_cam_poses.txt --groundtruth-objects $(CAB)/truth_objects_benchun123.txt \
	  --odometry rgbd --force
	$(VENV)/bin/npslam fbf-init $(CAB_OUT)/log $(CAB_OUT)/fbf $(CAB_SET) --force
	for m in ol r-slam nn np-graph; do \
	  $(VENV)/bin/npslam optimize $(CAB_OUT)/fbf $(CAB_OUT)/optimize-$$m --method $$m $(CAB_SET) --force || exit 1; done
	$(VENV)/bin/npslam report $(CAB_OUT)/optimize-ol $(CAB_OUT)/optimize-r-slam $(CAB_OUT)/optimize-nn \
	  $(CAB_OUT)/optimize-np-graph --out $(CAB_OUT)/report $(CAB_SET) --force

# 7-Scenes RedKitchen (334 real Kinect frames, ground truth from its pose.txt): YOLOX-Nano on the colour images
# (once, in the ground-truth run; the others re-ingest its detections.json), detect-ingest with each odometry
# (the true poses, whose np-graph map is the reference map; the RGB-D VO; the true poses plus a seeded drift
# of 0.3 m at the end, npslam_cli/sources/ingest/drift.py) -> fbf-init -> optimize (each method) -> report;
# then docs/reproductions.md's table (npslam_cli/sources/ingest/kitchen.py)
KIT := $(SHARED)/7scenes_redkitchen
KIT_OUT := runs/reproduce-kitchen
MODELS ?= $(dir $(SHARED:%/=%))models
KIT_METHODS := ol r-slam nn mu2016 np-graph
define kitchen_methods
	$(VENV)/bin/npslam fbf-init $(KIT_OUT)/$(1)/log $(KIT_OUT)/$(1)/fbf --force
	for m in $(KIT_METHODS); do \
	  $(VENV)/bin/npslam optimize $(KIT_OUT)/$(1)/fbf $(KIT_OUT)/$(1)/optimize-$$m --method $$m --force || exit 1; done
	$(VENV)/bin/npslam report $(foreach m,$(KIT_METHODS),$(KIT_OUT)/$(1)/optimize-$(m)) $(KIT_OUT)/$(1)/fbf \
	  --out $(KIT_OUT)/$(1)/report --force
endef
reproduce-kitchen: $(STAMP)
	$(VENV)/bin/npslam detect-ingest $(KIT) $(KIT_OUT)/gt/log --detector $(MODELS)/yolox_nano.onnx \
	  --classes $(MODELS)/coco80.names --odometry groundtruth --force
	$(call kitchen_methods,gt)
	$(VENV)/bin/npslam detect-ingest $(KIT) $(KIT_OUT)/vo/log --detections $(KIT_OUT)/gt/log/detections.json \
	  --odometry rgbd --force
	$(call kitchen_methods,vo)
	$(PY) -m npslam_cli.sources.ingest.drift $(KIT)/groundtruth.tum $(KIT_OUT)/drift.tum --end-drift 0.3 --seed 0
	$(VENV)/bin/npslam detect-ingest $(KIT) $(KIT_OUT)/drift/log --detections $(KIT_OUT)/gt/log/detections.json \
	  --odometry $(KIT_OUT)/drift.tum --force
	$(call kitchen_methods,drift)
	$(PY) -m npslam_cli.sources.ingest.kitchen $(KIT_OUT) | tee $(KIT_OUT)/table.md

# boxes without depth (bearings, docs/method.md "Bearings"): two real TUM detection logs, each with the ground truth
# as odometry (np-graph's map there is the reference map) and with drift drawn on it (seeds 0-2, 0.4 m at the end:
# there are no images to run an odometry on); every method, a report per run, the table in runs/reproduce-tum-boxes
TUMB_OUT := runs/reproduce-tum-boxes
TUMB_SEEDS ?= 0 1 2
TUMB_METHODS := ol r-slam nn mu2016 np-graph
define tumb_log
	for o in gt $(foreach s,$(TUMB_SEEDS),d$(s)); do \
	  odo=$$( [ $$o = gt ] && echo groundtruth || echo drifted:$${o#d} ); run=$(TUMB_OUT)/$(1)/$$o; \
	  $(VENV)/bin/npslam detect-ingest $(2) $$run/log --intrinsics $(3) --odometry $$odo --force || exit 1; \
	  $(VENV)/bin/npslam fbf-init $$run/log $$run/fbf --force || exit 1; \
	  for m in $(TUMB_METHODS); do \
	    $(VENV)/bin/npslam optimize $$run/fbf $$run/optimize-$$m --method $$m --force || exit 1; done; \
	  $(VENV)/bin/npslam report $(foreach m,$(TUMB_METHODS),$$run/optimize-$(m)) --out $$run/report --force || exit 1; \
	done
endef
reproduce-tum-boxes: $(STAMP)
	$(call tumb_log,fr3_long_office,$(SHARED)/tum_fr3_long_office_household,tum-fr3 --set ingest.format=yolo-boxes)
	$(call tumb_log,fr2_desk,$(SHARED)/tum_fr2_desk_oaslam,tum-fr2)
	$(PY) -m npslam_cli.sources.ingest.tum_boxes $(TUMB_OUT) | tee $(TUMB_OUT)/table.md

clean:
	rm -rf runs .pytest_cache .mypy_cache .ruff_cache

# deepfly: two commands set everything up on a fresh machine.
#   make demo   the main job on the bundled default: check and preview datasets/sample, one network
#               step of the shipped model, flights in the simulator (three environments, two lights,
#               three planners) and the paper's Table 2 depth check, all into out/demo
#   make test   exactly what CI runs: format check, clippy -D warnings, every test
#   make bench  benchmarks, writing target/bench/*.json and *.md

CARGO ?= cargo
DEMO_OUT ?= out/demo
DFINFER = $(CARGO) run --quiet --locked -p deepfly-infer --bin dfinfer --

.PHONY: all demo test fmt clippy unit bench sample model clean

all: test

demo:
	$(DFTRAIN) data check datasets/sample
	$(DFTRAIN) data stats datasets/sample
	$(DFTRAIN) data preview datasets/sample -o $(DEMO_OUT)/sample-sheet.png
	$(DFINFER) predict datasets/sample/maps/000014.png --model models/demo.safetensors --overlay $(DEMO_OUT)/predict-000014.png
	$(DFINFER) fly --source sim:forest,road,hall:1 --lighting normal,backlit --planner network,labeller,scanline --legs 6 --config configs/fly.toml --out $(DEMO_OUT)/fly
	$(DFINFER) depth-eval --source sim:forest,road,open,corridor,hall,stairs:1 --count 24 --out $(DEMO_OUT)/depth.json
	@echo "demo: see $(DEMO_OUT)/fly/summary.md, $(DEMO_OUT)/fly/*/trajectory.png and overlay-*.png, $(DEMO_OUT)/depth.md"

test: fmt clippy unit

fmt:
	$(CARGO) fmt --all -- --check

clippy:
	$(CARGO) clippy --workspace --all-targets --locked -- -D warnings

# What the tests drive on a fresh machine: pymavlink and MAVSDK (MAVLink autopilots),
# GStreamer with openh264enc (an RTP/H.264 camera), Python's safetensors (reads exported
# weights), Debian's chromium + playwright-core (dfannotate in a real browser). npm comes with
# the machine's Node.js; Debian's own is installed only where there is none.
APT_PACKAGES = gstreamer1.0-tools gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-bad chromium
SUDO = $(shell [ "$$(id -u)" = 0 ] || echo sudo)
BROWSER_TEST = crates/annotate/tests/browser
unit:
	python3 -c "import safetensors, numpy, pymavlink, mavsdk" 2>/dev/null || python3 -m pip install --quiet safetensors numpy pymavlink mavsdk
	{ gst-inspect-1.0 openh264enc && command -v chromium; } >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $(APT_PACKAGES) >/dev/null; }
	command -v npm >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends nodejs npm >/dev/null; }
	test -d $(BROWSER_TEST)/node_modules/playwright-core || (cd $(BROWSER_TEST) && npm ci --silent --no-audit --no-fund)
	$(CARGO) test --workspace --locked

# Re-creates the checked-in sample (a test checks that this reproduces it byte for byte).
sample:
	$(CARGO) run -p deepfly-train --bin dftrain -- data synth --env all --count 30 --seed 8 -o datasets/sample --val-every 6 --unlabelled 4 --force

# Re-creates models/ (models/README.md): 6,000 synthetic maps, configs/demo.toml, export, eval.
MODEL_RUN ?= runs/demo
DFTRAIN = $(CARGO) run --quiet --locked -p deepfly-train --bin dftrain --
model:
	# A finished dataset has its manifest; an interrupted one resumes.
	test -f datasets/synth-6000/manifest.json || $(DFTRAIN) data synth --env all --count 6000 --seed 11 -o datasets/synth-6000 --val-every 10
	@test ! -e $(MODEL_RUN) || { echo "$(MODEL_RUN) exists: move it away or set MODEL_RUN=..."; exit 1; }
	$(DFTRAIN) fit configs/demo.toml --run $(MODEL_RUN)
	mkdir -p models
	$(DFTRAIN) export $(MODEL_RUN) -o models/demo.safetensors
	$(DFTRAIN) eval $(MODEL_RUN) --split val --json > models/eval-synth-val.json
	$(DFTRAIN) eval $(MODEL_RUN) --data datasets/sample --gallery models/demo-sample.png --json > models/eval-sample.json
	cp $(MODEL_RUN)/curves.png models/demo-curves.png

bench:
	python3 -c "import numpy, safetensors" 2>/dev/null || python3 -m pip install --quiet numpy safetensors
	python3 -c "import cv2" 2>/dev/null || python3 -m pip install --quiet opencv-python-headless
	$(CARGO) bench -p deepfly-core --bench core --locked
	$(CARGO) build --release -p deepfly-infer --bin dfinfer --locked
	$(CARGO) bench -p deepfly-stereo --bench stereo --locked
	$(CARGO) bench -p deepfly-sim --bench render --locked
	$(CARGO) bench -p deepfly-train --bench synth --locked
	python3 -c "import torch" 2>/dev/null || python3 -m pip install --quiet torch
	$(CARGO) bench -p deepfly-train --bench model --locked
	$(CARGO) bench -p deepfly-infer --bench cycle --locked
	@echo "bench: see target/bench/{core,stereo,sim,synth,model,cycle}.md"

clean:
	$(CARGO) clean

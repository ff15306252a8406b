# The project's entry points. Each sets the machine up first (scripts/setup.sh, idempotent).
.PHONY: setup lint test docs run serve bench-service bench-learning bench-trainer bench-parity bench-first-pair bench-selection bench-queries bench-pace bench-render bench-webui bench-stats bench-methods bench-teach test-deploy clean

setup:
	@scripts/setup.sh

# ruff (configured in pyproject.toml): the lint rules, and the formatting (--check changes nothing)
lint: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

test: setup lint
	.venv/bin/pytest

# The Docker stack, built and run (tests/deploy/test_stack.py): the engine is started if none runs
# and stopped again afterwards, the stack is taken down with its volumes.
test-deploy: setup
	scripts/deploy-env.sh up
	RLHF_TEST_DEPLOY=1 .venv/bin/pytest tests/deploy/test_stack.py -s; rc=$$?; scripts/deploy-env.sh down; exit $$rc

run: setup
	.venv/bin/rlhf demo $(ARGS)

serve: setup
	.venv/bin/rlhf serve --host 127.0.0.1 --port 8000 --admin-token

bench-service: setup
	.venv/bin/python benchmarks/bench_service.py $(ARGS)

clean:
	rm -rf .venv data .pytest_cache

bench-learning: setup
	.venv/bin/python benchmarks/bench_learning.py

bench-trainer: setup
	.venv/bin/python benchmarks/bench_trainer.py

bench-selection: setup
	.venv/bin/python benchmarks/bench_selection.py

bench-queries: setup
	.venv/bin/python benchmarks/bench_queries.py $(ARGS)

bench-pace: setup
	.venv/bin/python benchmarks/bench_pace.py $(ARGS)

bench-render: setup
	.venv/bin/python benchmarks/bench_render.py

bench-webui: setup
	.venv/bin/python benchmarks/bench_webui.py

bench-stats: setup
	.venv/bin/python benchmarks/bench_stats.py $(ARGS)

bench-parity: setup
	.venv/bin/python benchmarks/bench_parity.py $(ARGS)

bench-first-pair: setup
	.venv/bin/python benchmarks/bench_first_pair.py $(ARGS)

bench-methods: setup
	.venv/bin/python benchmarks/bench_methods.py $(ARGS)

# The documentation site (mkdocs.yml, docs/) into site/; --strict: a broken link or a missing page fails
docs: setup
	.venv/bin/mkdocs build --strict

bench-teach: setup
	.venv/bin/python benchmarks/bench_teach.py $(ARGS)

# Checks run before each commit: `pip install pre-commit && pre-commit install` once per clone;
# `pre-commit run --all-files` runs them over the whole tree. `make lint` runs the same three checks
# (ruff check, ruff format --check, codespell) from the pinned .venv, without pre-commit.
# The revs must equal the versions pinned in requirements/lock.txt (ruff==0.17.7, codespell==2.4.3).
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check    # lint, configured in ruff.toml
      - id: ruff-format   # formatting, configured in ruff.toml
  - repo: https://github.com/codespell-project/codespell
    rev: v2.4.3
    hooks:
      - id: codespell     # spelling, configured in .codespellrc

"""The pre-commit hooks, `make lint` and the pinned lock agree (versions and checks)."""

from __future__ import annotations

import configparser
import os.path as osp
import re

import yaml

from tests.conftest import REPO_ROOT

#: pre-commit hook repository -> the package whose pinned version its rev must carry.
HOOK_PACKAGES = {
    'https://github.com/astral-sh/ruff-pre-commit': 'ruff',
    'https://github.com/codespell-project/codespell': 'codespell',
}


def _lock_versions() -> dict[str, str]:
    versions = {}
    with open(osp.join(REPO_ROOT, 'requirements', 'lock.txt'), encoding='utf-8') as f:
        for line in f:
            match = re.match(r'^([A-Za-z0-9_.\-]+)==([^\s#]+)', line)
            if match:
                versions[match.group(1).lower()] = match.group(2)
    return versions


def _lint_recipe() -> list[str]:
    with open(osp.join(REPO_ROOT, 'Makefile'), encoding='utf-8') as f:
        text = f.read()
    match = re.search(r'^lint:.*\n((?:\t.*\n)+)', text, flags=re.M)
    assert match, 'Makefile has no lint target'
    return [line.strip() for line in match.group(1).splitlines()]


def test_pre_commit_revs_match_the_lock():
    with open(osp.join(REPO_ROOT, '.pre-commit-config.yaml'), encoding='utf-8') as f:
        config = yaml.safe_load(f)
    lock = _lock_versions()
    seen = {}
    for repo in config['repos']:
        package = HOOK_PACKAGES.get(repo['repo'])
        if package is None:
            continue
        seen[package] = [hook['id'] for hook in repo['hooks']]
        assert package in lock, f'{package} is a pre-commit hook but not pinned in requirements/lock.txt'
        assert repo['rev'] == f'v{lock[package]}', (
            f'.pre-commit-config.yaml pins {package} at {repo["rev"]}, '
            f'requirements/lock.txt at {lock[package]}'
        )
    assert seen == {'ruff': ['ruff-check', 'ruff-format'], 'codespell': ['codespell']}, seen


def test_make_lint_runs_the_same_checks():
    recipe = _lint_recipe()
    assert any(line.endswith('ruff check .') for line in recipe), recipe
    assert any(line.endswith('ruff format --check .') for line in recipe), recipe
    assert any(line.endswith('codespell') for line in recipe), recipe


def test_codespell_config_skips_data_and_build_outputs():
    parser = configparser.ConfigParser()
    assert parser.read(osp.join(REPO_ROOT, '.codespellrc')), '.codespellrc is missing'
    skip = [s.strip() for s in parser['codespell']['skip'].split(',')]
    for entry in ('./data', './work_dirs', '*.pkl', '*.npz'):
        assert entry in skip, f'.codespellrc does not skip {entry}: {skip}'

"""Helpers for the engine tests that run tools/train.py / tools/test.py on the toy model.

``run_tool`` calls a tool's ``main()`` in the test process: the same argument handling, config
loading and exit messages as the command line, without paying ~8 s of imports per run. A
subprocess (``run_subprocess``) is kept for what needs one: stderr / exit codes, torchrun.
"""

from __future__ import annotations

import glob
import importlib.util
import itertools
import os
import os.path as osp
import subprocess
import sys

import torch

from tests.conftest import REPO_ROOT

HERE = osp.dirname(osp.abspath(__file__))
TOY_CONFIG = osp.join(HERE, 'configs', 'toy_config.py')
TOY_STAGE2_CONFIG = osp.join(HERE, 'configs', 'toy_stage2_config.py')
#: Seconds a toy subprocess may take before the test calls it hung (a rank left waiting in a
#: collective would sit there for the 30-minute process-group timeout).
RUN_TIMEOUT_S = 180

_tools: dict[str, object] = {}
_run_ids = itertools.count()


def _tool(name: str):
    if name not in _tools:
        spec = importlib.util.spec_from_file_location(
            f'_lags_tool_{name}', osp.join(REPO_ROOT, 'tools', f'{name}.py')
        )
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _tools[name] = module
    return _tools[name]


def run_tool(name: str, config: str, *args: str, cfg_options: tuple[str, ...] = ()) -> str | None:
    """Runs ``tools/<name>.py CONFIG ARGS --cfg-options ...`` in this process.

    ``toy_components`` must be importable (``monkeypatch.syspath_prepend(HERE)``). Each run gets
    its own ``experiment_name``, so mmengine's per-experiment logger and message hub are fresh.

    Returns:
        ``None`` when the tool returned, else the message of the ``SystemExit`` it raised.
    """
    if HERE not in sys.path:
        raise RuntimeError(f'run_tool needs {HERE} on sys.path (monkeypatch.syspath_prepend)')
    name_opt = f'experiment_name=toy_run_{os.getpid()}_{next(_run_ids)}'
    argv = [config, *args, '--cfg-options', name_opt, *cfg_options]
    try:
        _tool(name).main(argv)
    except SystemExit as exc:
        return str(exc.code)
    return None


def run_log(work_dir) -> str:
    """The text of every mmengine log file written under ``work_dir``."""
    texts = []
    for path in sorted(glob.glob(osp.join(str(work_dir), '*', '*.log'))):
        with open(path) as f:
            texts.append(f.read())
    return '\n'.join(texts)


def run_subprocess(args: list[str]) -> subprocess.CompletedProcess:
    """Runs ``args`` on CPU with ``toy_components`` importable; returns whatever the exit code."""
    env = dict(os.environ)
    env['CUDA_VISIBLE_DEVICES'] = '-1'
    env['PYTHONPATH'] = os.pathsep.join(p for p in (HERE, env.get('PYTHONPATH', '')) if p)
    return subprocess.run(args, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)


def finite_checkpoints(work_dir) -> list[str]:
    """Names of the ``*.pth`` in ``work_dir``, asserting that none holds NaN / inf or is partial."""
    from lags.engine.nonfinite import nonfinite_keys

    paths = sorted(glob.glob(osp.join(str(work_dir), '*.pth')))
    for path in paths:
        ckpt = torch.load(path, map_location='cpu', weights_only=False)
        assert nonfinite_keys(ckpt['state_dict']) == [], path
        assert nonfinite_keys(ckpt.get('optimizer', {})) == [], path
    assert not glob.glob(osp.join(str(work_dir), '.*.partial'))
    return [osp.basename(p) for p in paths]

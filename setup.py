"""Installs the ``lags`` package (an MMDetection3D 1.x plugin) from ``projects/LaGS/lags``.

``pip install .`` copies ``configs/`` and ``tools/`` into ``lags/.mim/`` so that
``mim train lags CONFIG`` and ``mim test lags CONFIG --checkpoint X`` find them, as
mmdet3d's own setup does. An editable install (``pip install -e .``, what ``make env``
does) links them instead, so edits to configs and tools are live.
"""

import os
import os.path as osp
import shutil
import sys

from setuptools import find_packages, setup

ROOT = osp.dirname(osp.abspath(__file__))
PACKAGE_ROOT = osp.join('projects', 'LaGS')
MIM_FILES = ('configs', 'tools', 'README.md', 'LICENSE')


def read_version() -> str:
    namespace: dict = {}
    with open(osp.join(ROOT, PACKAGE_ROOT, 'lags', 'version.py'), encoding='utf-8') as f:
        exec(f.read(), namespace)
    return namespace['__version__']


def read_requirements(name: str) -> list:
    """Reads ``requirements/<name>.txt``: one requirement per line, ``#`` comments."""
    path = osp.join(ROOT, 'requirements', f'{name}.txt')
    with open(path, encoding='utf-8') as f:
        lines = (line.split('#', 1)[0].strip() for line in f)
        return [line for line in lines if line and not line.startswith('-')]


def add_mim_extension() -> None:
    """Places configs/ and tools/ under lags/.mim: symlinks in develop mode, copies otherwise."""
    editable = any(arg in sys.argv for arg in ('develop', 'editable_wheel')) or (
        'egg_info' in sys.argv and os.environ.get('PIP_EDITABLE') == '1'
    )
    if 'bdist_wheel' in sys.argv or 'sdist' in sys.argv or 'install' in sys.argv:
        mode = 'copy'
    elif editable:
        mode = 'symlink'
    else:
        return
    mim_root = osp.join(ROOT, PACKAGE_ROOT, 'lags', '.mim')
    os.makedirs(mim_root, exist_ok=True)
    for name in MIM_FILES:
        src = osp.join(ROOT, name)
        dst = osp.join(mim_root, name)
        if not osp.exists(src):
            continue
        if osp.islink(dst) or osp.isfile(dst):
            os.remove(dst)
        elif osp.isdir(dst):
            shutil.rmtree(dst)
        if mode == 'symlink':
            os.symlink(osp.relpath(src, mim_root), dst)
        elif osp.isdir(src):
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns('__pycache__', '*.pyc'))
        else:
            shutil.copyfile(src, dst)


if __name__ == '__main__':
    add_mim_extension()
    setup(
        name='lags',
        version=read_version(),
        description='Latent Gaussian Splatting for 4D Panoptic Occupancy Tracking (MMDetection3D plugin)',
        long_description=open(osp.join(ROOT, 'README.md'), encoding='utf-8').read(),
        long_description_content_type='text/markdown',
        license='Apache-2.0',
        python_requires='>=3.10',
        package_dir={'': PACKAGE_ROOT},
        packages=find_packages(PACKAGE_ROOT),
        include_package_data=True,
        package_data={'lags': ['.mim/**/*', '.mim/*', 'ops/csrc/*.cpp']},
        install_requires=read_requirements('runtime'),
        extras_require={'tests': read_requirements('tests'), 'vis': read_requirements('vis')},
        zip_safe=False,
    )

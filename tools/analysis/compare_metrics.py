"""Print metric JSON files (``tools/test.py --out-metrics``) side by side.

python tools/analysis/compare_metrics.py LaGS=a.json Per-Frame=b.json [--keys STQ AQ mIoU]
python tools/analysis/compare_metrics.py LaGS=s0/a.json,s1/a.json Per-Frame=s0/b.json,s1/b.json

Several comma-separated files for one name (runs of several seeds) print their mean and, after
``±``, half their range (max - min) / 2.
"""

from __future__ import annotations

import argparse
import json
import math

DEFAULT_KEYS = ('STQ', 'AQ', 'STQ_1', 'AQ_1', 'mIoU', 'mIoU_things', 'mIoU_stuff', 'IoU')


def _lookup(res: dict, key: str) -> float | None:
    for name, v in res.items():
        if name == key or name.endswith('/' + key):
            return v
    return None


def metric_table(results: dict[str, dict[str, float] | list[dict[str, float]]], keys=DEFAULT_KEYS) -> str:
    """A text table with one column per result; a key is matched with or without a prefix.

    A result that is a list (runs of several seeds) prints ``mean ± (max - min) / 2`` of the runs
    that have the key (``-`` where none has it).
    """

    def value(res: dict | list[dict], key: str) -> str:
        runs = res if isinstance(res, list) else [res]
        values = [v for v in (_lookup(r, key) for r in runs) if v is not None]
        if not values:
            return '-'
        mean = sum(values) / len(values)
        if not isinstance(res, list):
            return f'{mean:.2f}'
        return f'{mean:.2f} ± {(max(values) - min(values)) / 2:.2f}'

    names = list(results)
    width = max(12, *(len(n) for n in names), *(len(value(results[n], k)) for n in names for k in keys))
    lines = [f'{"metric (%)":<12}' + ''.join(f'{n:>{width + 2}}' for n in names)]
    for key in keys:
        lines.append(f'{key:<12}' + ''.join(f'{value(results[n], key):>{width + 2}}' for n in names))
    return '\n'.join(lines)


def load_metrics(path: str) -> dict[str, float]:
    """One metric JSON file: a flat dict of metric name -> number (or null for NaN).

    Raises:
        ValueError: naming the file, when it is missing, unreadable, not JSON or not such a dict.
    """
    try:
        with open(path) as f:
            result = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f'metric file {path} cannot be read as JSON: {error}') from error
    if not isinstance(result, dict):
        raise ValueError(f'metric file {path} holds a {type(result).__name__}, expected a dict of metrics')
    return {k: math.nan if v is None else v for k, v in result.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('results', nargs='+', metavar='NAME=JSON[,JSON...]')
    parser.add_argument('--keys', nargs='+', default=list(DEFAULT_KEYS))
    args = parser.parse_args(argv)
    results = {}
    for item in args.results:
        if '=' not in item:
            parser.error(f'expected NAME=JSON, got {item!r}')
        name, path = item.split('=', 1)
        try:
            paths = path.split(',')
            runs = [load_metrics(p) for p in paths]
            results[name] = runs if len(paths) > 1 else runs[0]
        except ValueError as error:
            parser.error(str(error))
    print(metric_table(results, args.keys))


if __name__ == '__main__':
    main()

"""Print metric JSON files (``tools/test.py --out-metrics``) side by side.

python tools/analysis/compare_metrics.py LaGS=a.json Per-Frame=b.json [--keys STQ AQ mIoU]
"""

from __future__ import annotations

import argparse
import json
import math

DEFAULT_KEYS = ('STQ', 'AQ', 'STQ_1', 'AQ_1', 'mIoU', 'mIoU_things', 'mIoU_stuff', 'IoU')


def metric_table(results: dict[str, dict[str, float]], keys=DEFAULT_KEYS) -> str:
    """A text table with one column per result; a key is matched with or without a prefix."""

    def value(res: dict, key: str) -> str:
        for name, v in res.items():
            if name == key or name.endswith('/' + key):
                return f'{v:.2f}'
        return '-'

    names = list(results)
    width = max(12, *(len(n) for n in names))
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
    parser.add_argument('results', nargs='+', metavar='NAME=JSON')
    parser.add_argument('--keys', nargs='+', default=list(DEFAULT_KEYS))
    args = parser.parse_args(argv)
    results = {}
    for item in args.results:
        if '=' not in item:
            parser.error(f'expected NAME=JSON, got {item!r}')
        name, path = item.split('=', 1)
        try:
            results[name] = load_metrics(path)
        except ValueError as error:
            parser.error(str(error))
    print(metric_table(results, args.keys))


if __name__ == '__main__':
    main()

"""One line per benchmark of pytest-benchmark JSON files: name, median and mean [us], rounds, extra_info
(``pytest-benchmark compare`` tabulates the timings but not the extra_info, where e.g. the
proactive part's share of the M1 cycle is).

Usage: ``python benchmarks/summarise.py bench.json [more.json ...]`` (a file that is missing or
unreadable, e.g. from a stage cut short, is reported and skipped).
"""

import json
import sys


def main(paths: list[str]) -> int:
    for path in paths:
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, ValueError) as e:
            print(f"# {path}: unreadable ({e})")
            continue
        print(f"# {path}: {data.get('datetime', '?')}")
        for b in data.get("benchmarks", []):
            s = b["stats"]
            name = b["fullname"].split("::")[-1]
            extra = json.dumps(b.get("extra_info", {}))
            print(f"{name:70s} median {s['median'] * 1e6:10.1f} us  mean {s['mean'] * 1e6:10.1f} us  "
                  f"rounds {s['rounds']}  {extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

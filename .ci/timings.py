#!/usr/bin/env python3
"""Where a build's time went: the longest units of a `cargo build --timings` report.

Usage: timings.py REPORT.html [COUNT]. Prints the total compile time of every unit (both
cores together, so about twice the wall time of a well-parallel build) and the COUNT
(default 20) longest units, so a CI log says which crates a cold build waits for.
"""
import json
import re
import sys


def main() -> None:
    report = open(sys.argv[1], encoding="utf-8").read()
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    found = re.search(r"const UNIT_DATA = (\[.*?\n\]);", report, re.S)
    if not found:
        print(f"no unit data in {sys.argv[1]}")
        return
    units = [u for u in json.loads(found.group(1)) if u["duration"] > 0]
    total = sum(u["duration"] for u in units)
    print(f"{len(units)} units compiled, {total:.0f} s of compile time on all cores together")
    for unit in sorted(units, key=lambda u: -u["duration"])[:count]:
        print(f"{unit['duration']:8.1f} s  {unit['name']} {unit['version']}{unit['target']}")


if __name__ == "__main__":
    main()

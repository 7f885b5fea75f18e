"""How many successes the robot-contact and toppling rules take away, from ``keto evaluate`` records.

Every record keeps the task's own goal check (``goal``), whether the tool was still held
(``held``), the failure and, per task object, the steps it touched the tool and the robot. So one
run tells what the rule in force says (``success``) and what a laxer rule would have said:

* ``without the rules``: goal reached and tool held, whatever touched the objects (push had no
  robot-contact rule before step 6, and a toppled cylinder counted);
* of those, how many had the robot touch a task object, and how many now fail (and why).

    keto evaluate --task push --policy keto --tools test/other --episodes 200 --workers 2 --json push-other.json
    python benchmarks/robot_contact.py push-other.json [more.json ...] [--out summary.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

from keto.benchmark import tool_touched_every_moved_object

#: failures the rules add; an episode failing with one of these may have reached its goal
RULE_FAILURES = ("robot_contact", "object_toppled")


def summarise(result: dict[str, Any]) -> dict[str, Any]:
    records = result["records"]
    if records and "goal" not in records[0]:
        raise SystemExit(f"{result.get('task')}: records without 'goal' (made before the contact rules); rerun keto evaluate")
    lax = [r for r in records if r.get("goal") and r.get("held") and (r["failure"] is None or r["failure"] in RULE_FAILURES)]
    robot_touched = [r for r in lax if any(n > 0 for n in r.get("robot_contact_steps", [])) or r.get("contact_body")]
    now_fail = Counter(r["failure"] for r in lax if not r["success"])
    successes = [r for r in records if r["success"]]
    tool_only = [r for r in successes if tool_touched_every_moved_object(r)]
    return {
        "task": result["task"], "policy": result["policy"], "tools": result["tools"], "episodes": len(records),
        "successes": len(successes),
        "successes_without_rules": len(lax),
        "of_which_robot_touched_an_object": len(robot_touched),
        "of_which_now_fail": sum(now_fail.values()),
        "now_fail_by_reason": dict(now_fail),
        "successes_where_the_tool_touched_every_moved_object": len(tool_only),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("results", nargs="+", type=Path, help="JSON files written by keto evaluate --json")
    parser.add_argument("--out", type=Path, help="write the summaries as JSON")
    args = parser.parse_args(argv)
    rows = []
    for path in args.results:
        try:
            rows.append(summarise(json.loads(path.read_text())))
        except (OSError, ValueError, KeyError) as err:
            print(f"robot_contact.py: error: {path}: {err}", file=sys.stderr)
            return 2
    for r in rows:
        print(f"{r['task']} / {r['policy']} / {r['tools']}: {r['successes']}/{r['episodes']} successes under the rules; "
              f"{r['successes_without_rules']} without them, {r['of_which_robot_touched_an_object']} of which had the "
              f"robot touch a task object and {r['of_which_now_fail']} now fail {r['now_fail_by_reason']}; "
              f"{r['successes_where_the_tool_touched_every_moved_object']} successes had the tool touch every moved object")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

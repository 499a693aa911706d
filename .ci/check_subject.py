"""commit-msg hook (.pre-commit-config.yaml): a commit subject of at most 72 characters, detail in the body."""

import sys

MAX_SUBJECT = 72

subject = open(sys.argv[1], encoding="utf-8").readline().rstrip("\n")
if len(subject) > MAX_SUBJECT:
    sys.exit(f"commit subject is {len(subject)} characters (at most {MAX_SUBJECT}; put the detail in the body): {subject!r}")

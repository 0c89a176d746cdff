#!/usr/bin/python3
"""Runs every golden-file generator (gen_*.py beside this file) into the given output folder.
Each generator is a script taking the output folder as its only argument."""
import os
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
out = sys.argv[1]
os.makedirs(out, exist_ok=True)
failed = []
for name in sorted(os.listdir(here)):
    if name.startswith("gen_") and name.endswith(".py"):
        r = subprocess.run([sys.executable, os.path.join(here, name), out])
        print(f"{name}: {'ok' if r.returncode == 0 else 'FAILED'}")
        if r.returncode != 0:
            failed.append(name)
sys.exit(1 if failed else 0)

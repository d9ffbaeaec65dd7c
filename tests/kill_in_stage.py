"""Runs ``aqf ARGS...`` and SIGKILLs itself DELAY seconds after the study stage KEY begins (no
clean-up runs, as after a power cut). Used by tests/test_reproduce.py:

    python tests/kill_in_stage.py KEY DELAY reproduce --preset tiny --out DIR ...
"""

import dataclasses
import os
import signal
import sys
import threading

import aqf.reproduce.stages as stages
from aqf.cli import main

key, delay, argv = sys.argv[1], float(sys.argv[2]), sys.argv[3:]
run_stages = stages.run_stages


def killed_in(body):
    def run():
        threading.Timer(delay, lambda: os.kill(os.getpid(), signal.SIGKILL)).start()
        body()
        os.kill(os.getpid(), signal.SIGKILL)  # the stage ended first: die before it is recorded

    return run


def run_stages_killed_in(root, plan, echo=print, **kw):
    plan = [dataclasses.replace(st, run=killed_in(st.run)) if st.key == key else st for st in plan]
    return run_stages(root, plan, echo, **kw)


stages.run_stages = run_stages_killed_in
sys.exit(main(argv))

"""The tasks, one file each: peg.py (the worked example), connector.py, erase.py.

A task is a subclass of 01_collect.Task, registered in 01_collect.TASKS as
"tasks.FILE:Class" and imported on first use. docs/adding_a_task.md lists what to write.
"""

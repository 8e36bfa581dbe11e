"""The tasks beyond the peg, one file each (the peg is 01_collect's worked example).

A task is a subclass of 01_collect.Task, registered in 01_collect.TASKS as
"tasks.FILE:Class" and imported on first use. docs/adding_a_task.md lists what to write.
"""

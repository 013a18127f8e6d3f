"""The closed loop's lateral modes and the run-folder subfolder each writes (no dependencies: the sweep
runner and the report read it without importing the simulator)."""

MODE_FOLDERS = {"policy": "closed_loop", "lane": "closed_loop_lane"}
"""``--lateral`` mode -> its output folder in a run folder. ``policy``: the tracker follows the plan's path and
speed (full closed loop); ``lane``: it keeps the lane and the policy sets only the speed."""

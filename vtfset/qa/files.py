"""The names of the files the render stage writes per clip (the stage declares them; qa/render.py
writes them; the review server and `vtfset qa` read them)."""

SHEET = "sheet"  # + the image format's extension
PLOT = "trajectory.png"
VIDEO = "overlay.mp4"
METRICS = "qa.json"
FRAMES_DIR = "frames"

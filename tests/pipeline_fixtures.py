"""Recipes for the tests that run the pipeline: the short real-face videos of the encode and smooth
tests (probe..smooth), and a tiny synthetic corpus through every stage."""

RECIPE = """
name = "encode-test"
[track]
min_face_px = 64.0
min_clip_s = 1.0
[crop]
preset = "ultrafast"
[encode]
pack = "{pack}"
batch_size = 16
"""


def tiny_recipe(name: str, train: float, val: float, test: float) -> str:
    """Every stage on a tiny synthetic corpus (320x180, about a second per video), as fast as the
    stages go: few sampled frames in QA, small shards; the split shares by subject."""
    return f"""
name = "{name}"
[track]
min_face_px = 48.0
min_clip_s = 1.0
[crop]
preset = "ultrafast"
[render]
sample_frames = 2
worst_frames = 1
frame_images = false
detail_subdivisions = 1
sheet_panel_px = 96
[split]
train = {train}
val = {val}
test = {test}
balance = "subjects"
[shard]
target_bytes = 200000
"""

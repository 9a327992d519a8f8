"""A recipe for the short real-face videos the encode and smooth tests run through probe..smooth."""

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

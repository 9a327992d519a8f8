"""FLAME's parameter layout and sizes, in one place.

Every head model in vtfset, FLAME or the procedural stand-in, takes its
parameters in this layout, so coefficients from any encoder drive any head.
"""

from enum import IntEnum

# Coefficients per frame, as a DECA-compatible encoder regresses them.
N_SHAPE = 100
N_EXPRESSION = 50
N_POSE = 6
N_CAMERA = 3

# Where the two rotations sit inside the 6 pose values (axis-angle each).
GLOBAL_ROTATION = slice(0, 3)
JAW_ROTATION = slice(3, 6)


class Joint(IntEnum):
    """FLAME's kinematic tree; the pose vector drives ROOT and JAW only."""

    ROOT = 0
    NECK = 1
    JAW = 2
    LEFT_EYE = 3
    RIGHT_EYE = 4


N_JOINTS = len(Joint)
FLAME_PARENTS = (-1, 0, 1, 1, 1)  # root, neck (child of root), jaw and eyes (children of the neck)
ROTATION_ENTRIES = 9
# Pose correctives are driven by (R - I) of every joint but the root.
N_POSE_FEATURES = ROTATION_ENTRIES * (N_JOINTS - 1)

# Sizes inside FLAME's generic_model.pkl (FLAME 2020 and 2023).
FLAME_VERTICES = 5023
FLAME_FACES = 9976
FLAME_SHAPE_COMPONENTS = 300
FLAME_EXPRESSION_COMPONENTS = 100

# The five points a RetinaFace detector reports, in its order. Left and right
# are as seen in the image, so "left_eye" is the subject's right eye.
FIVE_POINT_NAMES = ("left_eye", "right_eye", "nose_tip", "mouth_left", "mouth_right")
N_LANDMARKS_68 = 68
# The same five points from the iBUG 68-point scheme (0-based): eye centres are
# the mean of each eye's six contour points.
IBUG68_FIVE_POINT_GROUPS = (
    tuple(range(36, 42)),
    tuple(range(42, 48)),
    (30,),
    (48,),
    (54,),
)
# The same five points in MediaPipe Face Mesh's numbering: eye centres are the mean of each eye's
# 16-point contour (its FACEMESH_RIGHT_EYE / FACEMESH_LEFT_EYE sets) and the mouth corners are the
# lip contour's ends. The nose is point 4, just above Face Mesh's tip (1): RetinaFace's nose point
# sits there (on 21 real clips QA's landmark error is 0.031 with 4 against 0.042 with 1, and 0.029
# against 0.041 on 12 held-out ones). For a head whose Face Mesh embedding is known but whose 68
# points are not (FLAME without DECA's landmark file), QA measures with these.
MESH_FIVE_POINT_GROUPS = (
    (33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246),
    (263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388, 466),
    (4,),
    (61,),
    (291,),
)

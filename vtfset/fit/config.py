"""The fit stage's settings (the recipe's [fit] section), declared by the stage that reads them."""

from __future__ import annotations


from vtfset.settings import section, setting


@section
class FitConfig:
    """Jaw, expression, head rotation and camera fitted to Face Mesh's points, the whole clip at once."""

    enabled: bool = setting(True, "fit the encoder's motion to the dense landmarks; false: the fit stage passes the "
                                  "encoder's coefficients through unchanged (its record says so)")
    iterations: int = setting(20, "L-BFGS iterations over the whole clip (fixed, so a rerun gives the same bytes)",
                              min=1, max=10000)
    robust_px: float = setting(3.0, "scale of the robust (Cauchy) reprojection loss, 512-crop pixels: residuals "
                                    "well above it count little", min=0.01, max=100.0)
    weight_lips: float = setting(4.0, "weight of Face Mesh's lip points", min=0.0, max=1000.0)
    weight_jaw_line: float = setting(1.0, "weight of the chin and lower face outline", min=0.0, max=1000.0)
    weight_contour: float = setting(0.1, "weight of the rest of the face outline (cheeks, temples: their "
                                         "points slide along the silhouette as the head turns)", min=0.0, max=1000.0)
    weight_interior: float = setting(1.0, "weight of every other point (eyes, brows, nose)", min=0.0, max=1000.0)
    prior_exp: float = setting(0.5, "prior on the expression, per unit of coefficient squared (FLAME's are N(0, 1))",
                               min=0.0, max=1e6)
    prior_jaw: float = setting(5.0, "prior on the jaw rotation, per radian squared (its side-to-side and roll "
                                     "components get 10 x this)", min=0.0, max=1e6)
    anchor_rotation: float = setting(0.0, "pull of the head's global rotation towards the encoder's, per radian squared "
                                          "(0: free)", min=0.0, max=1e9)
    temporal_pose: float = setting(2000.0, "penalty on the head and jaw rotations' frame-to-frame acceleration, "
                                           "per radian squared", min=0.0, max=1e9)
    temporal_exp: float = setting(2.0, "penalty on the expression's frame-to-frame acceleration", min=0.0, max=1e9)
    temporal_cam: float = setting(2000.0, "penalty on the camera's frame-to-frame acceleration (relative scale, "
                                          "translation in model units x 100)", min=0.0, max=1e9)
    max_residual_px: float = setting(13.0, "median reprojection residual (512-crop pixels) above which the clip is "
                                           "flagged fit_residual_high (set on 21 real clips: 6.5-14.3 px, median "
                                           "9.5; it flags the 2 worst; docs/fit.md)", min=0.0, max=1000.0)

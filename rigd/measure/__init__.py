"""The paper's method (Botha & Els, Part 2, section 3), one small module per step.

    undistort -> tracker (keypoints, matching) -> outliers (vertical motion)
    -> homography (road plane, RANSAC) -> clustering (tyre / road / outliers)
    -> contact (eq. 7) -> road_velocity (parallax line) -> tyre_velocity -> slip (eq. 8)

`motion` fits each surface's plane motion (homography) and evaluates it at the contact
point; by default the velocities come from there (the paper's lines in `velocity` remain
fitted and selectable), see `estimator` for where and why the defaults deviate.
`windows` picks the keypoints tracked (the contact-patch window, the road-only region);
`bootstrap` gives the first pair's motions (no model yet: the road's shear by phase
correlation, the tyre by SIFT); `quality` the contact row's standard error and the tyre
speed's edge-row correction that feed step 10's validity gates.
`estimator.SlipEstimator` holds all the state and runs the steps in frame order.
"""

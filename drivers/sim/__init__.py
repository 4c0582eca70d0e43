"""Synthetic contact-patch scenes with ground truth: the simulated world of rigd.

A tyre rolls on a textured road plane; a pinhole camera with an OpenCV lens, fixed to the
hub, low and inboard, looks along the axle at the inner sidewall, slightly down, so the
contact point sits mid-image with the tyre above and the road below at a grazing angle.

Public API::

    from drivers.sim.scenarios import SCENARIOS, get_scenario   # named presets
    from drivers.sim.scene import Scene                          # render + truth
    from drivers.sim.writer import write_scene                   # video, truth.csv, ...
    from drivers.sim.truth import TruthRow, read_truth

    scene = Scene(get_scenario("braking-ramp", duration_s=2.0))
    img = scene.render(i)            # uint8 HxW, frame i at scene.time_s(i)
    row = scene.truth(i)             # TruthRow (also scene.truth_at(t_s), render_at(t_s))

Conventions (also written into scene.json):

* hub frame: X forward, Y along the axle towards the camera, Z up, origin at the wheel
  centre; the road is ``Z = -R_e(t)`` (wheel-centre height = loaded/effective radius).
* image x grows to the right; the road moves towards +x when driving forward (-x for an
  outboard camera, `side=-1`), and so does the tyre at the contact point while the
  wheel turns forwards.
* truth image quantities (`contact_x_px`, `contact_y_px`, `v_road_contact_px_s`,
  `v_tyre_contact_px_s`) are in the UNDISTORTED image with the same camera matrix
  (``cv2.initUndistortRectifyMap(K, dist, None, K, ...)``); speeds are horizontal,
  px/s, of the road material and of the tyre material at the contact point (where the
  tyre meets the road below the hub, on the visible sidewall face).
* slip ``s = (omega R_e - V) / V`` (SAE sign), ``omega = V (1 + s) / R_e``; `t_s` is the
  trigger time = mid-exposure.

Model limits: the sidewall is a surface of revolution (a plane face plus a ~1 cm bulge
towards the camera) rotating rigidly (so points at radius r move at omega*r, slower
higher up), clipped flat by the road at the contact patch; no load-dependent bulge near
the patch, no tread deformation or sliding inside the patch; a static shadow and
vignetting; motion blur by sub-frame averaging; noise from a bank of seeded fields.
`CameraConfig.side = -1` puts the camera outboard (mirrored view, road moving to -x).
"""

"""Star-field calibration of the three-camera head: cameras, mounts and inclinometer.

The paper's calibration leaves a 1.71" mean error between estimated and true star vectors
(section 2.2, Table 1 item 7). This package calibrates from a turntable capture of star fields
with known time and a surveyed site, all frames at once, and says how well it did:

* :mod:`calibration.plan` -- the capture plan (turntable positions with reversals, frames,
  dwell, weather limits), a TOML file;
* :mod:`calibration.capture` -- runs a plan on the devices into a session folder, with live
  star counts;
* :mod:`calibration.twin` -- the digital twin a calibration is captured from, and the capture
  from it;
* :mod:`calibration.model` -- the parameter vector (per camera f, principal point, k1, k2,
  optional p1, p2, the mount as a small rotation about the nominal one; per sample the
  attitude) and the measurement model (paper eqs. 2-4);
* :mod:`calibration.fit` -- the fit's pipeline, one module per step: the session's readings
  and centroids (``session_data``, ``sky``), the plate-solve bootstrap (``bootstrap``),
  identification (``matching``), the robust sparse least squares (``lsq``), model choice
  (``model_choice``), the gauge (body Z = the turntable axis), inclinometer biases and turntable
  zero (``gauge``, ``shared``), cross-validation (``crossval``); writes the calibrated device file
  with uncertainties (``result``);
* :mod:`calibration.report` -- residuals against the noise floor, vector maps, projection
  uncertainty over each field, parameters, correlations, cross-validation, PNG and Rerun.

The command line is ``hil calibrate plan | capture | solve | report`` (hil/cli/calibrate_app.py);
docs/calibration.md describes its use and limits, docs/calibration-method.md the method.
"""

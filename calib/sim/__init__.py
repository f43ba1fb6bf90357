"""The digital twin: simulated sessions of the OptiTrack + DWM1000 rig that write the files a real rig writes.

- :mod:`calib.sim.radio`: the DW1000 ranging model and its frozen default profile (PROFILE.md: parameters, fit).
- :mod:`calib.sim.geometry`: obstacles (boxes of a material) and people (cylinders) on each tag-anchor path.
- :mod:`calib.sim.fields`: smooth random fields (shadowing, multipath) over the tag's position.
- :mod:`calib.sim.motion`: a pedestrian walking a path with the tag in hand.
- :mod:`calib.sim.scenarios`: lab, venue and office sessions after the paper.
- :mod:`calib.sim.run`: :func:`~calib.sim.run.simulate`, one run directory per call (``oluc simulate``); the Motive
  export it writes is :func:`calib.mocap.write_motive_csv`, beside its reader.
- :mod:`calib.sim.calibration`: the profile against Fontaine IIoT19 (``python -m calib.sim.calibration``).
"""

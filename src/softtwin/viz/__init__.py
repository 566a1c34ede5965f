"""What the viewers show of the robot, built once for every viewer.

``scene``
    The 3D scene's geometry and its one style (:func:`~softtwin.viz.scene.scene_geometry`: a disc
    at both ends of every module, the actuators as segments, the target; sizes and colours), used
    by the Foxglove scene and the ROS 2 markers alike.
``foxglove``
    The Foxglove messages (``foxglove.FrameTransform`` / ``PoseInFrame`` / ``SceneUpdate`` as
    plain data, and their JSON Schemas) for the recordings (:mod:`softtwin.recording`) and the
    live view (:mod:`softtwin.foxglove_live`).

Nothing here does I/O; SI units (m), quaternions (x, y, z, w) from :mod:`softtwin.model.rotations`.
"""

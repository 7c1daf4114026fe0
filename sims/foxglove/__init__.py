"""SIMS in Foxglove (and Lichtblick): the channels a viewer gets, live and recorded.

- :mod:`sims.foxglove.channels` (pure): what each bus message becomes in a viewer: the
  key's own channel (its JSON schema), and the viewer-only channels derived from it
  (``foxglove.FrameTransform`` / ``foxglove.PoseInFrame`` per arm and side, a
  ``foxglove.SceneUpdate`` coloured by the applied MSF, labels by name, service health).
  The recorder and the live server both use it, so a recording and the live view have
  the same channels and open with one layout.
- :mod:`sims.foxglove.server`: ``sims foxglove``, a Foxglove WebSocket server
  (``foxglove.websocket.v1``, Foxglove's own SDK) fed from a namespace.
- :mod:`sims.foxglove.layout`: the shipped layout (docs/foxglove/sims-layout.json).
"""

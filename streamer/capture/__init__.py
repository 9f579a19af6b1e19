"""Live input from capture systems (OptiTrack NatNet, Qualisys QTM RT) as :class:`~streamer.core.frames.CaptureFrame`.

Sans-I/O parts (no sockets, no clocks): :mod:`.spec` (the ``--input`` URL), :mod:`.convert` (units and axes),
:mod:`.natnet_client` (the NatNet client protocol object), :mod:`.qtm_client` (QTM packets and labels to frames),
:mod:`.order` (no frame twice). Thin asyncio pumps: :mod:`.sources` (``NatNetSource``, ``QtmSource``) and
:mod:`.servers` (the replay servers that play a take as Motive or QTM would).
"""

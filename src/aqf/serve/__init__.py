"""Serving a trained policy to robots: ``protocol`` (msgpack over websockets), ``service`` (one
inference per request), ``server`` (``aqf serve``), ``client`` (``PolicyClient``, ``RemoteAgent``,
``aqf client``)."""

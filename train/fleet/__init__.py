"""The robot's side of the fleet: the wire format by layer (framing, values, descriptor and map codecs,
snapshot messages, the downlink, what a message may state), keys, their files and signatures, the Zenoh transport, the
publisher and the fleet config."""

__all__ = ["auth", "compression", "config", "descriptor_codec", "downlink", "framing", "keyfiles", "limits",
           "map_codec", "messages", "publisher", "transport", "values"]

"""The robot's side of the fleet: the wire format by layer (framing, values, descriptor and map codecs,
snapshot messages, the downlink), keys and signatures, the Zenoh transport, the publisher and the fleet config."""

__all__ = ["auth", "compression", "config", "descriptor_codec", "downlink", "framing", "map_codec", "messages",
           "publisher", "transport", "values"]

"""The fusion node: admission of robots' messages, its cache and outputs, the node itself and its command, the
local fleet demo."""

__all__ = ["admission", "cache", "fleet_demo", "localfleet", "node", "outputs", "serve"]

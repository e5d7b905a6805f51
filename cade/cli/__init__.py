"""The command-line entry points: the composition root on top of the layers. Each wires the
runtime, the shield and the server together for one command; nothing below imports them."""

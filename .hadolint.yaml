# DL3008 (pin apt package versions): the image takes Debian's security updates of the GL
# libraries at each build; the Python side, where versions matter, is pinned by pip.
ignored:
  - DL3008

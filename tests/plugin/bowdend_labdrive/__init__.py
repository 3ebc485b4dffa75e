"""LabDrive: an example bowdend driver plugin (the wire table is in codec.py and README.md)."""

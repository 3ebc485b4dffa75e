"""The shipped systemd units, network file and drop-ins, installed as package data of
bowdend.systemd (`bowdend install-service` copies them into place)."""

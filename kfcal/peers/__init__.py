"""Peers: other tools' calibration methods, implemented anew, and the held-out scores that compare any
method with kfcal's on a real recording (score.py knows no method)."""

"""The patient's slave site: impedance reference, adaptive impedance control, patients."""

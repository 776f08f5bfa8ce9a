"""The patient's slave site: impedance reference model, adaptive impedance control, patient models."""

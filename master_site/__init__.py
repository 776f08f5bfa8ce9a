"""The therapist's master site: training trajectory, HJI-RBF controller, simulated 2-link arm."""

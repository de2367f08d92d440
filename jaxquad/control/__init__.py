"""References, the guidance frame and the controllers."""

"""Training loops shared by the trainers."""

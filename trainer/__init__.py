"""The PEBBLE + DUO trainer (issues 3-5). Empty until the trainer lands."""

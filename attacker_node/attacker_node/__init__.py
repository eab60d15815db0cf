"""Topic-level BIM attacker node and its attack core."""

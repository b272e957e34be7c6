"""Following branches through the frames of a flight: tracking, temporal fusion, and what they are judged by."""

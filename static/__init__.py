"""The console's static web files (served by the app at /)."""

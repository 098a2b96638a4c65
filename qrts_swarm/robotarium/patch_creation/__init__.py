"""rps 2.1's patch_creation: the robot drawing of the figure."""

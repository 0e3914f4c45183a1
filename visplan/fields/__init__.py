"""The control vector field of eq. (23), one module per mechanism."""

"""Rendering: backend selection, frame loop, EXR/display outputs, video, verify, farm."""

import warnings

# colour-science warns at import that its optional plotting needs matplotlib; avstim never plots
# through colour, so the warning only confuses users.
warnings.filterwarnings("ignore", message='"Matplotlib" related API features are not available')

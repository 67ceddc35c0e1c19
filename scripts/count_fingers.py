"""Records in a rehearsal checkpoint's config how its fingers differ from its fingering's
(`rehearsal.against_fingering`: notes moved to other fingers, notes the fingering left out
that it plays), planning the fingering again on the rehearsal's plan. Rehearsals record
this when they are saved; this is for one saved before they did.

    python scripts/count_fingers.py CHECKPOINT_DIR [CHECKPOINT_DIR ...]
"""

import sys
from pathlib import Path

from cantabile_core import rehearsal

if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for directory in sys.argv[1:]:
        try:
            counts = rehearsal.record_against_fingering(Path(directory))
        except ValueError as error:
            sys.exit(f"{directory}: {error}")
        moved, added = counts["moved"], counts["added"]
        print(f"{directory}: {moved} note{'s' * (moved != 1)} moved to other fingers, "
              f"{added} note{'s' * (added != 1)} the fingering left out played")

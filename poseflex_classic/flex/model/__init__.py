"""The flexible arm's model: PCC kinematics (:mod:`.arm`), the scene (:mod:`.scene`) and the
paper's shape prior (:mod:`.shape_prior`). Camera geometry is shared with the serial arm and lives
in :mod:`poseflex_classic.camera`."""

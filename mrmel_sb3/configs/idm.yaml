# Human-like driving: every AV runs IDM (no training). The baseline the table is relative to is everyone human at penetration 0.
base: base
method: idm
controller: idm
experts: []

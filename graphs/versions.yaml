name: versions
description: The paper's six versions side by side.
include: [v1.yaml, v2.yaml, v3.yaml, v4.yaml, v5.yaml, v6.yaml]

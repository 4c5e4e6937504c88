"""Offline datasets of feature and gripper velocities, and the offline model comparison of paper 000
VII-B (Table I, Fig. 9): ``dataset`` records and reads them, ``evaluate`` trains and scores the
models on them, ``commands`` holds the ``shapeservo dataset`` and ``shapeservo eval-models`` commands.
"""

"""The front end: raw sensor data → observations (line extraction from scans, scan matching).

Front-end code turns one record into observations and keeps no state between records, so it
can be tested scan by scan and run in parallel.
"""

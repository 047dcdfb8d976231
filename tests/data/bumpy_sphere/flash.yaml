intensity:
- 0.06
- 0.06
- 0.06
position:
- 0.02
- 0.0
- 0.0

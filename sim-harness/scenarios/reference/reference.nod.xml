<?xml version="1.0" encoding="UTF-8"?>
<!-- Reference scenario (the authors' Flow network): 4-way one-lane priority junction whose centre node has
     radius 7.44 m, as in the reference code. SUMO then puts the junction border 10.64 m from the centre
     (3.2 m lane width + 7.44 m), so the arm end nodes sit at 60.64 m to give 50 m approaches and 50 m exits
     measured from the junction border. 30 m/s.
     Centre node C at the origin; one end node per arm (S, E, N, W), where the approach edge X2C starts and the
     exit edge C2X ends. netconvert puts each one-lane edge 1.6 m to the right of the arm's axis (right-hand
     traffic) and cuts the junction out of it. -->
<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/nodes_file.xsd">
    <node id="C" x="0.00" y="0.00" type="priority" radius="7.44"/>
    <node id="S" x="0.00" y="-60.64" type="dead_end"/>
    <node id="E" x="60.64" y="0.00" type="dead_end"/>
    <node id="N" x="0.00" y="60.64" type="dead_end"/>
    <node id="W" x="-60.64" y="0.00" type="dead_end"/>
</nodes>

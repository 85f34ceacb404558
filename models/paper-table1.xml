<?xml version="1.0" encoding="UTF-8"?>
<!-- The paper's Table 1 ("Model description for the motion service",
     Steinbauer et al., section 4) as printed, inside a model root. CanService
     is added (it has no rules here) so that the dependency has a component
     to point to. Import: candiag model import models/paper-table1.xml -->
<model name="paper-table1">
  <component id="MotionService">
    <rule class="SPAWNS-PROCESS-RULE">
      <property name="min-process-count">6</property>
    </rule>
    <rule class="DIRECT-DEPENDENCY-RULE">
      <property name="component-id">CanService</property>
    </rule>
    <rule class="PERIODIC-EVENT-PRODUCTION-RULE">
      <property name="max-sleep-time">150</property>
      <property name="event-name">MotionDelta</property>
    </rule>
  </component>
  <component id="CanService"/>
</model>
